"""``farm doctor [--rig PATH] [--json]``: check every configured device (build, connect, one sample, disconnect).

Each device is checked on its own with a time limit, so one missing device neither hides the others nor
hangs the command. The report names, per device, its driver, a state (``ok``, ``config_error``,
``connect_failed``, ``no_sample``, ``disconnect_failed``, ``timeout``), a short summary of the sample and,
when something is wrong, the driver's message, which says what to check. Exit code 0 only when every
device is ``ok``. For a hardware rig it also reports the deployment's safety settings (``safety``): the
workspace box and target speed limits, the wrench and sensor-age limits, the gripper's squeeze cap.
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from app.cli.arguments import positive_float
from app.cli.output import emit, progress
from farm_core.devices.base import Device
from farm_core.errors import ConfigurationError, FarmError
from farm_core.rig.config import RigConfig, load_rig_config
from farm_core.rig.registry import driver_factory
from farm_core.rig.rig import build_rig

if TYPE_CHECKING:
    from sim.world import SimWorld


def register(sub: Any) -> None:
    p = sub.add_parser("doctor", help="check every configured device and say what to fix")
    p.add_argument("--rig", default=os.environ.get("FARM_RIG", "sim"), help="'sim', 'emulated' or a rig TOML file")
    p.add_argument("--timeout", type=positive_float, default=10.0, help="seconds allowed per device (default 10)")
    p.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    p.set_defaults(handler=run)


def summarize(sample: Any) -> dict[str, Any]:
    """A short JSON-able description of one device sample."""
    out: dict[str, Any] = {"t_ns": int(sample.t_ns)}
    for name in ("seq", "tracked", "present_position_ticks", "goal_position_ticks", "torque_enabled", "error"):
        if hasattr(sample, name):
            out[name] = getattr(sample, name)
    if getattr(sample, "image", None) is not None:
        out["image_shape"] = list(sample.image.shape)
    if hasattr(sample, "position_m"):
        out["position_m"] = np.round(sample.position_m, 4).tolist()
    if hasattr(sample, "width_m"):
        out["width_m"] = round(float(sample.width_m), 5)
    if hasattr(sample, "present_load"):
        out["present_load"] = float(sample.present_load)
    if hasattr(sample, "T_base_ee"):
        out["position_m"] = np.round(sample.T_base_ee[:3, 3], 4).tolist()
    return out


def check_device(device: Device[Any], sample_timeout_s: float) -> dict[str, Any]:
    """Connect, read one sample, disconnect; returns ``{"state", "message", "sample"}``."""
    try:
        device.connect()
    except FarmError as err:
        return {"state": "connect_failed", "message": str(err)}
    except Exception as err:  # a vendor error a driver did not wrap: still report it
        return {"state": "connect_failed", "message": f"{type(err).__name__}: {err}"}
    result: dict[str, Any]
    try:
        sample = device.read(timeout_s=sample_timeout_s)
        result = {"state": "ok", "message": "connected and streaming", "sample": summarize(sample)}
    except Exception as err:
        result = {"state": "no_sample", "message": str(err)}
    try:
        device.disconnect()
    except Exception as err:
        if result["state"] == "ok":
            result = {"state": "disconnect_failed", "message": str(err), "sample": result.get("sample")}
    return result


def _with_timeout(device: Device[Any], timeout_s: float) -> dict[str, Any]:
    box: dict[str, Any] = {}

    def target() -> None:
        box.update(check_device(device, sample_timeout_s=timeout_s / 2))

    t = threading.Thread(target=target, name=f"doctor-{device.name}", daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        return {"state": "timeout", "message": f"no result within {timeout_s:.0f} s: the device or its driver hangs"}
    return box


def diagnose(rig_spec: str, timeout_s: float = 10.0) -> dict[str, Any]:
    """The doctor report for ``rig_spec`` (``"sim"``, ``"emulated"`` or a TOML path) as a dict.

    An emulated rig's emulators run while its devices are checked; the report says where they listened.
    """
    cfg = load_rig_config(rig_spec)
    if cfg.emulators is None:
        return diagnose_config(cfg, timeout_s)
    from app.config import Settings
    from app.services.emulated_rig import start_emulated_hardware

    hardware = start_emulated_hardware(cfg, Settings().resolved_data_dir(), progress)
    try:
        report = diagnose_config(hardware.rig_config(), timeout_s)
    finally:
        hardware.stop()
    report["emulators"] = {
        "episode": hardware.media.episode_mcap,
        "arm_host": hardware.arm_host,
        "gripper_port": hardware.gripper_port,
        "natnet_command_port": hardware.natnet_command_port,
    }
    return report


def diagnose_config(cfg: RigConfig, timeout_s: float = 10.0) -> dict[str, Any]:
    """The doctor report for a parsed rig (see :func:`diagnose`)."""
    report: dict[str, Any] = {"rig": cfg.name, "kind": cfg.kind, "devices": {}}
    devices: dict[str, tuple[str, Device[Any] | None, str | None]] = {}
    world: SimWorld | None = None
    if cfg.kind == "sim":
        from sim.rig import SimRig  # build_rig has loaded the simulation for this rig already

        rig = build_rig(cfg)
        # the simulated devices stream only while the world runs: let it run in real time for the checks
        if isinstance(rig, SimRig):
            world = rig.world
            world.set_realtime_autostart(1.0)
        for kind, sim_dev in rig.devices().items():
            devices[kind] = ("sim", sim_dev, None)
    else:
        for kind, dcfg in cfg.devices.items():
            try:
                factory = driver_factory(kind, dcfg.driver)
                devices[kind] = (dcfg.driver, factory(f"{cfg.name}.{kind}", dcfg.settings()), None)
            except FarmError as err:
                devices[kind] = (dcfg.driver, None, str(err))
    for kind, (driver, maybe_dev, config_error) in devices.items():
        progress(f"doctor: {kind} ({driver}) ...")
        t0 = time.monotonic()
        if maybe_dev is None:
            entry: dict[str, Any] = {"state": "config_error", "message": config_error}
        else:
            entry = _with_timeout(maybe_dev, timeout_s)
        entry = {"driver": driver, "ok": entry["state"] == "ok", **entry, "elapsed_s": round(time.monotonic() - t0, 3)}
        if kind == "tactile" and maybe_dev is not None:
            # the estimator's marker shear reads this sensor's dots against its own pattern, or the shipped one
            reference = getattr(maybe_dev, "marker_reference", None)
            entry["marker_reference"] = (
                f"own ({reference.digest})"
                if reference is not None
                else "shipped (a real sensor: run 'farm calibrate tactile-reference' and set marker_reference)"
            )
        progress(f"doctor: {kind}: {entry['state']}: {entry['message']}")
        report["devices"][kind] = entry
    if world is not None:
        world.close()
    if not devices:
        raise ConfigurationError(f"rig '{cfg.name}' configures no devices")
    report["ok"] = all(d["ok"] for d in report["devices"].values())
    if cfg.kind == "hardware":
        report["safety"] = deployment_safety(cfg)
    return report


def deployment_safety(cfg: RigConfig) -> dict[str, Any]:
    """What keeps a policy rollout on the rig safe (its ``[safety]`` and ``[deployment]`` tables, the
    gripper's squeeze cap, franky's force reaction), one line of it on standard error."""
    from farm_core.control.deployment_settings import parse_deployment, parse_safety, safety_summary

    where = f"rig '{cfg.name}'"
    devices = {kind: d.settings() for kind, d in cfg.devices.items()}
    summary = safety_summary(parse_safety(cfg.safety, where), parse_deployment(cfg.deployment, where), devices)
    progress(
        "doctor: safety: workspace {lo} .. {hi} m, targets <= {v} m/s, wrench <= {f} N / {t} N m, sensor frames "
        "<= {age:.0f} ms old, squeeze cap {pwm} (XL430 pwm_limit), franky force reaction {fr} N".format(
            lo=summary["workspace_min_m"],
            hi=summary["workspace_max_m"],
            v=summary["max_linear_speed_m_s"],
            f=summary["max_force_n"],
            t=summary["max_torque_nm"],
            age=summary["max_sensor_age_s"] * 1e3,
            pwm=summary["gripper_pwm_limit"],
            fr=summary["arm_force_limit_n"],
        )
    )
    return summary


def run(args: argparse.Namespace) -> int:
    report = diagnose(args.rig, args.timeout)
    emit(report, args.json)
    return 0 if report["ok"] else 1
