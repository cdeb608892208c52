"""The emulated rig's gripper bus, motion-capture server and tactile stream, in a process of their own.

``python -m farm_core.devices.emulators.bus_host SPEC_JSON`` starts an XL430 emulator on a pseudo-terminal
(:class:`~farm_core.devices.emulators.dynamixel_pty.XL430Emulator`) and a NatNet server on loopback
(:class:`~farm_core.devices.emulators.natnet_server.NatNetServer`) that streams a recorded pose track
(:class:`~farm_core.devices.emulators.pose_track.PoseTrack`) at the track's rate. It then prints one
JSON line ``{"ready": true, "gripper_port": "/dev/pts/N", "natnet_command_port": P}`` and serves.

A process of its own, like the real motor and the Motive PC: the emulators answer on time whatever the
server's threads hold (the GIL). Standard input carries commands, one a line, each answered by one JSON
line: ``unplug gripper`` (the pty goes away, as when the cable is pulled), ``stall pose`` / ``resume pose``
(the server stops / resumes streaming frames), ``stall tactile`` / ``resume tactile`` (the tactile stream
stops / resumes delivering frames, as a GelSight that hangs), ``register NAME`` (a control-table value of the motor).
The host exits when standard input closes (its owner ended, however it ended) or on ``quit``.

SPEC_JSON: ``{"motor_id": 1, "initial_position_ticks": 700, "pose_file": "pose.npz", "pose_rate_hz":
120.0, "rigid_body_id": 1, "rigid_body": "umi_gripper", "tactile_pattern": "tactile/%05d.png", "tactile_fifo":
"tactile.fifo", "tactile_rate_hz": 25.0}`` (the tactile fields are optional).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from typing import Any, TextIO

from farm_core.devices.emulators.dynamixel_pty import XL430Emulator
from farm_core.devices.emulators.natnet_server import NatNetServer, NatNetServerConfig, RigidBodyState
from farm_core.devices.emulators.pose_track import PoseTrack
from farm_core.devices.emulators.tactile_stream import TactileStream


@dataclass(frozen=True)
class BusHostSpec:
    """What the host emulates: the motor (id, power-up position in ticks) and the tracked body."""

    pose_file: str
    pose_rate_hz: float = 120.0
    motor_id: int = 1
    initial_position_ticks: int = 2048
    rigid_body_id: int = 1
    rigid_body: str = "gripper"
    tactile_pattern: str | None = None
    tactile_fifo: str | None = None
    tactile_rate_hz: float = 25.0


class BusHost:
    """The running emulators and the commands that act on them."""

    def __init__(self, spec: BusHostSpec) -> None:
        self.spec = spec
        track = PoseTrack(spec.pose_file)
        body = RigidBodyState(spec.rigid_body_id, spec.rigid_body)
        self.gripper = XL430Emulator((spec.motor_id,), initial_position=spec.initial_position_ticks)
        self.natnet = NatNetServer(NatNetServerConfig(rate_hz=spec.pose_rate_hz, bodies=[body]))
        self.natnet.set_pose_fn(spec.rigid_body_id, track.pose_at)
        self.tactile: TactileStream | None = None
        if spec.tactile_pattern and spec.tactile_fifo:
            self.tactile = TactileStream(spec.tactile_pattern, spec.tactile_fifo, spec.tactile_rate_hz)

    def start(self) -> dict[str, Any]:
        """Start both emulators; returns the ready line's fields."""
        self.gripper.start()
        self.natnet.start()
        ready: dict[str, Any] = {
            "ready": True,
            "gripper_port": self.gripper.port,
            "natnet_command_port": self.natnet.command_port,
        }
        if self.tactile is not None:
            ready["tactile_fifo"] = str(self.tactile.start().fifo)
        return ready

    def stop(self) -> None:
        if self.tactile is not None:
            self.tactile.stop()
        self.natnet.stop()
        if not self.gripper.unplugged:
            self.gripper.stop()

    def command(self, line: str) -> dict[str, Any]:
        """Run one command line (see the module docstring); returns its answer."""
        words = line.split()
        match words:
            case ["unplug", "gripper"]:
                self.gripper.unplug()
            case ["stall", "pose"]:
                self.natnet.streaming = False
            case ["resume", "pose"]:
                self.natnet.streaming = True
            case ["stall" | "resume" as verb, "tactile"]:
                if self.tactile is None:
                    return {"ok": False, "error": "this host streams no tactile frames"}
                if verb == "stall":
                    self.tactile.stall()
                else:
                    self.tactile.resume()
            case ["register", name]:
                try:
                    return {"ok": True, "value": self.gripper.register(name)}
                except KeyError:
                    return {"ok": False, "error": f"no control-table field '{name}'"}
            case _:
                return {"ok": False, "error": f"unknown command {line.strip()!r}"}
        return {"ok": True}


def serve(spec: BusHostSpec, commands: TextIO, answers: TextIO) -> None:
    """Run the host until ``commands`` ends or says ``quit``; every answer is one JSON line on ``answers``."""
    host = BusHost(spec)
    try:
        answers.write(json.dumps(host.start()) + "\n")
        answers.flush()
        for line in commands:
            if line.strip() == "quit":
                break
            if line.strip():
                answers.write(json.dumps(host.command(line)) + "\n")
                answers.flush()
    finally:
        host.stop()


def main(argv: list[str]) -> None:
    if len(argv) != 1:
        raise SystemExit("usage: python -m farm_core.devices.emulators.bus_host SPEC_JSON")
    serve(BusHostSpec(**json.loads(argv[0])), sys.stdin, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1:])
