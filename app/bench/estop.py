"""E-stop latency on the emulated hardware rig: gripper torque off and the arm at rest, in milliseconds.

The emulated rig (``rigs/emulated.toml``: franky-sim for the arm, the XL430 emulator on a pty for the
gripper, the recorded-episode sources for the sensors) runs the lab's own runtime. Each trial streams the
arm along y at ``--speed`` for a second, then calls the runtime's e-stop, as the API's ``/rig/estop``
does, and measures from that call:

- ``answer_ms``: until the e-stop call returns (what the API answers after);
- ``torque_off_ms``: until the XL430 emulator's ``torque_enable`` register reads 0 (the motor's own state,
  read through the emulator's command channel);
- ``arm_rest_ms``: until the arm's measured TCP speed stays below ``REST_SPEED_M_S`` for good;
- ``arm_travel_mm``: how far the TCP moved after the call.

The target is ``TARGET_MS`` for the gripper and the arm (issue 27): ``meets_target`` says whether the
slowest trial held it. The emulators answer when their processes get the CPU: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.cli.output import progress
from app.services.emulated_rig import start_emulated_hardware
from app.services.rig_runtime import RigRuntime
from farm_core.devices.interfaces import Arm
from farm_core.devices.samples import ArmState
from farm_core.errors import ConfigurationError, DeviceError, SafetyError
from farm_core.rig import build_rig, load_rig_config
from farm_core.rig.emulated import EmulatedHardware

TARGET_MS = 50.0
#: below this TCP speed (m/s) the arm counts as at rest
REST_SPEED_M_S = 0.005
#: how often targets go to the arm while it moves (Hz), as the policy runner streams them
STREAM_RATE_HZ = 25.0
#: how long after the e-stop the arm is watched (s)
WATCH_S = 1.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", default="rigs/emulated.toml", help="the emulated rig file")
    parser.add_argument("--trials", type=int, default=5, help="e-stops to time")
    parser.add_argument("--speed", type=float, default=0.04, help="arm speed before the e-stop (m/s)")
    parser.add_argument("--data-dir", type=Path, default=None, help="where the emulators' files go (default: temp)")


def _stream(rig_arm: Arm, direction: float, speed_m_s: float, seconds: float) -> None:
    """Stream targets moving the TCP along y at ``speed_m_s`` for ``seconds``."""
    T = np.array(rig_arm.current_pose(), dtype=np.float64)
    period = 1.0 / STREAM_RATE_HZ
    for k in range(int(seconds * STREAM_RATE_HZ)):
        target = T.copy()
        target[1, 3] += direction * speed_m_s * period * (k + 1)
        try:
            rig_arm.send_target(target)
        except SafetyError:  # the e-stop latched the arm: the rest of the motion is refused, as it must be
            return
        time.sleep(period)


def _arm_after(states: list[ArmState], t0_ns: int) -> tuple[float | None, float]:
    """(ms until the TCP speed stays below REST_SPEED_M_S, mm travelled) after ``t0_ns``."""
    pts = [(s.t_ns, np.asarray(s.T_base_ee)[:3, 3]) for s in states if s.t_ns >= t0_ns]
    if len(pts) < 2:
        return None, 0.0
    t = np.array([p[0] for p in pts], dtype=np.float64)
    xyz = np.stack([p[1] for p in pts])
    speed = np.linalg.norm(np.diff(xyz, axis=0), axis=1) / np.maximum(np.diff(t) * 1e-9, 1e-6)
    moving = np.nonzero(speed >= REST_SPEED_M_S)[0]
    rest_ns = t[moving[-1] + 1] if moving.size else t[0]
    travel = float(np.linalg.norm(xyz - xyz[0], axis=1).max())
    return (rest_ns - t0_ns) / 1e6, travel * 1e3


def _poll_torque_off(hardware: EmulatedHardware, t0_ns: int, out: list[int]) -> None:
    """Read the XL430 emulator's ``torque_enable`` from ``t0_ns`` on until it is 0; append when it was."""
    while time.monotonic_ns() - t0_ns < 1e9:
        if hardware.command("register torque_enable")["value"] == 0:
            out.append(time.monotonic_ns())
            return


def _trial(runtime: RigRuntime, hardware: EmulatedHardware, direction: float, speed: float) -> dict[str, Any]:
    rig = runtime.rig
    assert rig is not None and rig.arm is not None
    states: list[ArmState] = []
    lock = threading.Lock()

    def keep(s: ArmState) -> None:
        with lock:
            states.append(s)

    unsubscribe = rig.arm.subscribe(keep)
    try:
        mover = threading.Thread(target=_stream, args=(rig.arm, direction, speed, 1.0), daemon=True)
        mover.start()
        time.sleep(0.7)  # at speed
        torque_off_ns: list[int] = []
        t0_ns = time.monotonic_ns()
        poller = threading.Thread(target=_poll_torque_off, args=(hardware, t0_ns, torque_off_ns), daemon=True)
        poller.start()
        answered_s = runtime.estop("benchmark")
        poller.join(2.0)
        torque_off_ms = (torque_off_ns[0] - t0_ns) / 1e6 if torque_off_ns else None
        mover.join(2.0)  # its targets after the e-stop are refused (the arm latched)
        time.sleep(WATCH_S)
    finally:
        unsubscribe()
    with lock:
        rest_ms, travel_mm = _arm_after(states, t0_ns)
    runtime.reset()
    return {
        "answer_ms": round(answered_s * 1e3, 2),
        "torque_off_ms": None if torque_off_ms is None else round(torque_off_ms, 2),
        "arm_rest_ms": None if rest_ms is None else round(rest_ms, 1),
        "arm_travel_mm": round(travel_mm, 2),
    }


def _summary(trials: list[dict[str, Any]], key: str) -> dict[str, float | None]:
    values = [t[key] for t in trials if t[key] is not None]
    if not values:
        return {"median": None, "max": None}
    return {"median": round(statistics.median(values), 2), "max": round(max(values), 2)}


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.trials < 1 or not 0.0 < args.speed <= 0.2:
        raise ConfigurationError("--trials must be >= 1 and --speed in (0, 0.2] m/s")
    cfg = load_rig_config(args.rig)
    with tempfile.TemporaryDirectory(prefix="farm-bench-estop-") as tmp:
        data_dir = args.data_dir or Path(tmp)
        hardware = start_emulated_hardware(cfg, data_dir, progress)
        runtime = RigRuntime(lambda: build_rig(hardware.rig_config()))
        try:
            runtime.start()
            if runtime.rig is None:
                raise DeviceError(f"the emulated rig did not connect: {runtime.snapshot().message}")
            trials = []
            for i in range(args.trials):
                trials.append(_trial(runtime, hardware, 1.0 if i % 2 == 0 else -1.0, args.speed))
                progress(f"e-stop {i + 1}/{args.trials}: {trials[-1]}")
        finally:
            runtime.close()
            hardware.stop()
    torque, rest = _summary(trials, "torque_off_ms"), _summary(trials, "arm_rest_ms")
    meets = all(v["max"] is not None and v["max"] <= TARGET_MS for v in (torque, rest))
    return {
        "bench": "estop",
        "rig": str(args.rig),
        "speed_m_s": args.speed,
        "target_ms": TARGET_MS,
        "answer_ms": _summary(trials, "answer_ms"),
        "torque_off_ms": torque,
        "arm_rest_ms": rest,
        "arm_travel_mm": _summary(trials, "arm_travel_mm"),
        "meets_target": meets,
        "trials": trials,
    }
