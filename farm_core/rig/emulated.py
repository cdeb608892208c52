"""The emulated hardware rig: every real driver of a rig file against an emulator of its device.

:class:`EmulatedHardware` starts the emulators of a rig file's ``[emulators]`` table
(:class:`~farm_core.rig.emulator_settings.EmulatorSettings`) and gives the rig file back with each device
pointed at its emulator (:meth:`EmulatedHardware.rig_config`), so that :func:`farm_core.rig.build_rig`
builds the real drivers, which then speak their real protocols:

* ``franky`` (arm): FCI of franky-sim, a MuJoCo Franka serving the libfranka protocol on a loopback
  address (:mod:`farm_core.devices.emulators.franka_table`, optionally with a virtual table), in a child
  process;
* ``dynamixel`` (gripper): protocol 2.0 bytes of an XL430 emulator on a pseudo-terminal, and
  ``optitrack`` (pose): NatNet from an emulated Motive on loopback UDP streaming the episode's tracked
  poses, and ``gelsight_mini`` (tactile): the episode's tactile frames written into a FIFO at their rate
  (:mod:`farm_core.devices.emulators.tactile_stream`), which the driver reads through OpenCV as it reads
  a camera; all three in a second child process (:mod:`farm_core.devices.emulators.bus_host`), whose
  standard input takes fault commands (``unplug gripper``, ``stall pose``, ``stall tactile``);
* ``realsense`` (camera): the driver's own file path (a librealsense recording) of the recorded
  episode's frames, played at the rate they were recorded
  (:mod:`farm_core.devices.emulators.episode_playback`).

The children end when :meth:`EmulatedHardware.stop` runs, and on their own when their owner's process
ends (their standard input closes). A device whose driver has no emulator is a configuration error.
"""

from __future__ import annotations

import json
import os
import socket
import sys
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from farm_core.devices.emulators.child_process import EmulatorProcess
from farm_core.devices.emulators.episode_playback import PlaybackMedia
from farm_core.devices.emulators.tactile_stream import FFMPEG_CAPTURE_OPTIONS
from farm_core.errors import ConfigurationError, DeviceError
from farm_core.rig.config import DeviceConfig, RigConfig
from farm_core.rig.emulator_settings import EmulatorSettings, parse_emulator_settings

#: the driver each device kind is emulated for
EMULATED_DRIVERS = {
    "arm": "franky",
    "gripper": "dynamixel",
    "pose": "optitrack",
    "camera": "realsense",
    "tactile": "gelsight_mini",
}
#: libfranka's command port, which franky-sim binds on its loopback address
FCI_PORT = 1337


def free_loopback_host(first: int = 100, last: int = 199) -> str:
    """A loopback address 127.0.0.N (``first`` <= N <= ``last``) whose FCI port nobody has bound."""
    for n in range(first, last + 1):
        host = f"127.0.0.{n}"
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, FCI_PORT))
            except OSError:
                continue
            return host
    raise DeviceError(f"no free loopback address in 127.0.0.{first}..{last} for franky-sim (FCI port {FCI_PORT})")


def emulator_settings(cfg: RigConfig) -> EmulatorSettings:
    """The rig's ``[emulators]`` settings; ConfigurationError when it has none or a device lacks an emulator."""
    if cfg.emulators is None:
        raise ConfigurationError(f"rig '{cfg.name}' has no [emulators] table: it is not an emulated rig")
    for kind, dcfg in cfg.devices.items():
        if dcfg.driver != EMULATED_DRIVERS[kind]:
            raise ConfigurationError(
                f"rig '{cfg.name}': devices.{kind}.driver '{dcfg.driver}' has no emulator (an emulated rig "
                f"runs '{EMULATED_DRIVERS[kind]}' for the {kind})"
            )
    return parse_emulator_settings(cfg.emulators, f"rig '{cfg.name}'")


class EmulatedHardware:
    """The running emulators of one emulated rig (see the module docstring)."""

    def __init__(self, cfg: RigConfig, media: PlaybackMedia, log_dir: str | Path) -> None:
        self.cfg = cfg
        self.settings = emulator_settings(cfg)
        self.media = media
        self.log_dir = Path(log_dir)
        self.arm_host: str | None = None
        self.gripper_port: str | None = None
        self.natnet_command_port: int | None = None
        self.tactile_fifo: str | None = None
        self._bus: EmulatorProcess | None = None
        self._arm: EmulatorProcess | None = None

    def _device(self, kind: str) -> dict[str, Any]:
        dcfg = self.cfg.devices.get(kind)
        return dcfg.settings() if dcfg is not None else {}

    # -- lifecycle ---------------------------------------------------------------------------------------
    def start(self) -> Self:
        """Start the emulators the rig's devices need and wait until each is ready (or raise DeviceError)."""
        try:
            if {"gripper", "pose", "tactile"} & set(self.cfg.devices):
                self._start_bus()
            if "arm" in self.cfg.devices:
                self._start_arm()
        except BaseException:
            self.stop()
            raise
        return self

    def _start_bus(self) -> None:
        gripper, pose = self._device("gripper"), self._device("pose")
        spec = {
            "pose_file": self.media.pose_file,
            "pose_rate_hz": self.media.pose_rate_hz,
            "motor_id": int(gripper.get("motor_id", 1)),
            "initial_position_ticks": self.settings.gripper_initial_ticks,
            "rigid_body_id": self.settings.rigid_body_id,
            "rigid_body": str(pose.get("rigid_body", "gripper")),
        }
        if "tactile" in self.cfg.devices:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            spec["tactile_pattern"] = self.media.tactile_source
            spec["tactile_fifo"] = str(self.log_dir.resolve() / f"tactile-{os.getpid()}.pngpipe")
            spec["tactile_rate_hz"] = self.media.tactile_rate_hz
            # the driver's OpenCV reads the pipe frame by frame, not after seconds of probing (this process's
            # FFmpeg captures only: the emulated rig's GelSight is the one that reads through FFmpeg)
            os.environ.setdefault("OPENCV_FFMPEG_CAPTURE_OPTIONS", FFMPEG_CAPTURE_OPTIONS)
        argv = [sys.executable, "-m", "farm_core.devices.emulators.bus_host", json.dumps(spec)]
        self._bus = EmulatorProcess("gripper bus + NatNet", argv, self.log_dir / "bus_host.log")
        ready = json.loads(self._bus.start(lambda line: line.startswith('{"ready"'), self.settings.startup_timeout_s))
        self.gripper_port = str(ready["gripper_port"])
        self.natnet_command_port = int(ready["natnet_command_port"])
        self.tactile_fifo = ready.get("tactile_fifo")

    def _start_arm(self) -> None:
        host = self.settings.arm_host or free_loopback_host()
        argv = [sys.executable, "-m", "farm_core.devices.emulators.franka_table", "--hostname", host]
        if self.settings.arm_table_z_m is not None:
            argv += ["--table-z", str(self.settings.arm_table_z_m)]
        argv.append("--exit-on-stdin-eof")
        # franky-sim renders nothing, but MuJoCo must not pick a display that is not there
        self._arm = EmulatorProcess("franky-sim", argv, self.log_dir / "franky_sim.log", env={"MUJOCO_GL": "egl"})
        self._arm.start(lambda line: "Connect to the server" in line, self.settings.startup_timeout_s)
        self.arm_host = host

    def stop(self) -> None:
        """Stop every emulator (idempotent)."""
        for proc in (self._arm, self._bus):
            if proc is not None:
                proc.stop()
        self._arm = self._bus = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # -- the rig -----------------------------------------------------------------------------------------
    def connection_settings(self) -> dict[str, dict[str, Any]]:
        """Per device kind, the settings that point its driver at its emulator (they replace the file's)."""
        m = self.media
        out: dict[str, dict[str, Any]] = {
            "camera": {
                "serial": m.camera_serial,
                "playback_file": m.camera_file,
                "repeat_playback": True,
                "width": m.camera_width,
                "height": m.camera_height,
                "fps": m.camera_fps,
            },
        }
        if self.tactile_fifo is not None:
            # the episode holds FEATS crops already; the bus host streams them in a loop at their rate
            out["tactile"] = {"source": self.tactile_fifo, "raw": False, "loop": False, "rate_hz": m.tactile_rate_hz}
        if self.natnet_command_port is not None:
            out["pose"] = {
                "server_ip": "127.0.0.1",
                "local_ip": "127.0.0.1",
                "multicast": False,
                "command_port": self.natnet_command_port,
                "rate_hz": m.pose_rate_hz,
            }
        if self.gripper_port is not None:
            out["gripper"] = {"port": self.gripper_port}
        if self.arm_host is not None:
            out["arm"] = {"ip": self.arm_host, "realtime": "ignore"}
        return out

    def rig_config(self) -> RigConfig:
        """The rig file with every device pointed at its running emulator (and no ``[emulators]`` table)."""
        connections = self.connection_settings()
        devices: dict[str, DeviceConfig] = {}
        for kind, dcfg in self.cfg.devices.items():
            if kind not in connections:
                raise DeviceError(f"the {kind}'s emulator is not running: start() the emulated hardware first")
            fields = {**dcfg.settings(), **connections[kind], "driver": dcfg.driver}
            devices[kind] = DeviceConfig.model_validate(fields)
        return RigConfig(
            name=self.cfg.name,
            kind="hardware",
            devices=devices,
            safety=self.cfg.safety,
            deployment=self.cfg.deployment,
        )

    def command(self, line: str) -> dict[str, Any]:
        """Send a command to the gripper bus, NatNet and tactile host (``unplug gripper``, ``stall pose``,
        ``stall tactile``, ``register torque_enable``, ...); returns its JSON answer."""
        if self._bus is None:
            raise DeviceError("the gripper bus and NatNet emulators are not running")
        answer: dict[str, Any] = json.loads(self._bus.request(line))
        return answer
