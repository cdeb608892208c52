"""``farm calibrate width|hand-eye|tactile-reference``: the guided calibration flows on a rig, from the terminal.

``width``: a slow closing sweep of the gripper with the wrist camera measuring the gap between ArUco
markers 0 and 1 (automatic once started; ``--yes`` skips the confirmation). ``hand-eye``: the person moves
the arm to ``--poses`` rest poses and presses Enter at each (``--auto`` captures every ``--interval``
seconds instead). ``tactile-reference``: a second of the tactile sensor with nothing touching becomes its
marker-dot reference (``tactile_reference.png``; put its path in the rig file as the GelSight Mini's
``marker_reference``). Instructions go to standard error; the result is saved under ``--calibration-dir``
(default ``$FARM_DATA_DIR/calibration``) and printed (one JSON object with ``--json``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.cli.arguments import int_at_least, non_negative_float, positive_float
from app.cli.output import emit, progress
from farm_core.calibration.flows import CalibrationFlow, make_flow
from farm_core.calibration.hand_eye import HandEyeConfig
from farm_core.calibration.width_fit import MIN_SWEEP_STEPS
from farm_core.errors import ConfigurationError
from farm_core.rig.rig import Rig, build_rig

if TYPE_CHECKING:
    from sim.world import SimWorld


def default_calibration_dir() -> Path:
    return Path(os.environ.get("FARM_DATA_DIR", "data")) / "calibration"


def register(sub: Any) -> None:
    p = sub.add_parser("calibrate", help="guided calibrations: gripper width map, hand-eye, tactile reference")
    csub = p.add_subparsers(dest="calibration", required=True, metavar="CALIBRATION")

    w = csub.add_parser("width", help="width<->motor fit from a slow closing sweep (ArUco markers 0 and 1)")
    _common(w)
    w.add_argument("--steps", type=int_at_least(MIN_SWEEP_STEPS), default=12, help="sweep steps (default 12)")
    w.add_argument("--settle", type=non_negative_float, default=0.5, help="seconds to settle at each step")
    w.add_argument("--marker-size-m", type=positive_float, default=0.012, help="side of the black marker square (m)")
    w.add_argument("--offset-m", type=float, default=0.0, help="marker centre distance with the fingers closed (m)")
    w.add_argument("--yes", action="store_true", help="do not ask before closing the gripper")
    w.set_defaults(handler=run_width)

    h = csub.add_parser("hand-eye", help="OptiTrack frame -> robot base (Tsai), from arm/tracker pose pairs")
    _common(h)
    h.add_argument(
        "--poses", type=int_at_least(HandEyeConfig.min_poses), default=10, help="number of rest poses (default 10)"
    )
    h.add_argument("--auto", action="store_true", help="capture every --interval seconds instead of on Enter")
    h.add_argument("--interval", type=non_negative_float, default=5.0)
    h.set_defaults(handler=run_hand_eye)

    t = csub.add_parser(
        "tactile-reference", help="the tactile sensor's marker-dot pattern without contact (for the marker shear)"
    )
    _common(t)
    t.add_argument("--frames", type=int_at_least(1), default=None, help="frames median-combined (default: one second)")
    t.add_argument("--yes", action="store_true", help="capture at once instead of waiting for Enter")
    t.set_defaults(handler=run_tactile_reference)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", default=os.environ.get("FARM_RIG", "sim"), help="'sim' or a rig TOML file")
    p.add_argument("--calibration-dir", type=Path, default=None, help="where results are saved")
    p.add_argument("--json", action="store_true", help="print one JSON object on standard output")


def _drive(flow: CalibrationFlow, wait: Any) -> dict[str, Any]:
    step = flow.start()
    while flow.state == "running":
        progress(f"[{step.index + 1}/{step.total}] {step.instruction}")
        wait()
        step = flow.capture()
        if step.last_sample is not None:
            progress(f"  captured: {step.last_sample}")
    record = flow.finish()
    progress(f"saved {record.path}")
    return {"kind": record.kind, "path": str(record.path), "result": record.result}


def _need(rig: Rig, *kinds: str) -> None:
    missing = [k for k in kinds if getattr(rig, k) is None]
    if missing:
        raise ConfigurationError(f"rig '{rig.name}' has no {', '.join(missing)}: this calibration needs them")


def _sim_world(rig: Rig) -> SimWorld | None:
    """The simulated world of a sim rig, running in real time so that its devices stream (else None)."""
    if not rig.is_sim:
        return None
    from sim.rig import SimRig  # the simulation is loaded for a simulated rig only

    if not isinstance(rig, SimRig):
        return None
    rig.world.set_realtime_autostart(1.0)
    return rig.world


def run_width(args: argparse.Namespace) -> int:
    rig = build_rig(args.rig)
    _need(rig, "gripper", "camera")
    assert rig.gripper is not None and rig.camera is not None
    out_dir = args.calibration_dir or default_calibration_dir()
    world = _sim_world(rig)
    # the simulated fingers carry markers of the model's size and offset
    aruco = world.aruco_width_config(*rig.camera.resolution) if world is not None else None
    with rig.gripper, rig.camera:
        flow = make_flow(
            "width",
            rig,
            out_dir,
            steps=args.steps,
            settle_s=args.settle,
            marker_size_m=args.marker_size_m,
            offset_m=args.offset_m,
            aruco=aruco,
        )
        progress(
            f"Width sweep of '{rig.gripper.name}': remove everything from between the fingers and keep ArUco "
            "markers 0 and 1 in the wrist camera's view; the gripper closes slowly."
        )
        if not args.yes:
            progress("Press Enter to start the sweep (Ctrl+C to abort).")
            sys.stdin.readline()
        result = _drive(flow, lambda: None)
    if world is not None:
        world.close()
    emit(result, args.json)
    return 0


def run_hand_eye(args: argparse.Namespace) -> int:
    rig = build_rig(args.rig)
    _need(rig, "arm", "pose")
    assert rig.arm is not None and rig.pose is not None
    out_dir = args.calibration_dir or default_calibration_dir()
    world = _sim_world(rig)

    def wait() -> None:
        if args.auto:
            time.sleep(args.interval)
        else:
            progress("  press Enter to capture")
            sys.stdin.readline()

    with rig.arm, rig.pose:
        flow = make_flow("hand-eye", rig, out_dir, n_poses=args.poses)
        result = _drive(flow, wait)
    if world is not None:
        world.close()
    emit(result, args.json)
    return 0


def run_tactile_reference(args: argparse.Namespace) -> int:
    rig = build_rig(args.rig)
    _need(rig, "tactile")
    assert rig.tactile is not None
    out_dir = args.calibration_dir or default_calibration_dir()
    world = _sim_world(rig)

    def wait() -> None:
        if not args.yes:
            progress("  press Enter to capture")
            sys.stdin.readline()

    try:
        with rig.tactile:
            flow = make_flow("tactile-reference", rig, out_dir, frames=args.frames)
            result = _drive(flow, wait)
    finally:
        if world is not None:
            world.close()
    # a TOML basic string (JSON's escapes are TOML's), of the absolute path: the rig may be served from elsewhere
    result["rig_setting"] = f"marker_reference = {json.dumps(result['result']['image'])}"
    progress(f"add to the rig file under [devices.tactile]: {result['rig_setting']}")
    emit(result, args.json)
    return 0
