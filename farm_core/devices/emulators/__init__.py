"""Protocol emulators for the real drivers: each speaks the device's real wire protocol.

- :mod:`.dynamixel_pty`: an XL430-W250-T on a pseudo-terminal (DYNAMIXEL protocol 2.0), built from
  :mod:`.dynamixel_protocol` (the packet framing), :mod:`.xl430_control_table` and :mod:`.xl430_motor`
  (one motor's registers and dynamics).
- :mod:`.natnet_server`: an OptiTrack Motive NatNet server on loopback UDP.
- :mod:`.realsense_bag`: a RealSense recording (.bag) written through a librealsense software device.
"""
