"""``farm doctor`` and ``farm calibrate`` on rig files whose devices are the protocol emulators."""

from __future__ import annotations

import argparse
import json
import socket
from pathlib import Path
from typing import Any

import pytest

from app.cli.commands import calibrate as calibrate_command
from app.cli.commands import doctor as doctor_command
from farm_core.devices.emulators.dynamixel_pty import XL430Emulator
from farm_core.devices.emulators.natnet_server import NatNetServer
from farm_core.devices.emulators.realsense_bag import write_recording
from farm_core.errors import ConfigurationError
from farm_core.rig.config import load_rig_config

REPO = Path(__file__).resolve().parents[2]


def _unused_loopback() -> str:
    for last in range(150, 200):
        host = f"127.0.0.{last}"
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex((host, 1337)) != 0:
                return host
    raise RuntimeError("no unused loopback address")


def gripper_rig(port: str, name: str = "g") -> str:
    return (
        f'name = "{name}"\nkind = "hardware"\n[devices.gripper]\ndriver = "dynamixel"\nport = "{port}"\n'
        "latency_timer_ms = 100\n"
    )


def _last_json(out: str) -> dict[str, Any]:
    return json.loads(out.strip().splitlines()[-1])


def cli(argv: list[str]) -> int:
    """``farm ARGV`` for doctor/calibrate through their own parsers (the full parser imports every command)."""
    parser = argparse.ArgumentParser(prog="farm")
    sub = parser.add_subparsers(dest="command")
    doctor_command.register(sub)
    calibrate_command.register(sub)
    args = parser.parse_args(argv)
    return int(args.handler(args))


def doctor(argv: list[str]) -> int:
    return cli(["doctor", *argv])


def test_example_lab_rig_parses_with_every_device() -> None:
    cfg = load_rig_config(REPO / "rigs" / "fr3-lab.toml")
    assert cfg.kind == "hardware"
    assert {k: d.driver for k, d in cfg.devices.items()} == {
        "camera": "realsense",
        "tactile": "gelsight_mini",
        "pose": "optitrack",
        "gripper": "dynamixel",
        "arm": "franky",
    }


def test_doctor_reports_each_device_with_advice(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    recording = write_recording(tmp_path / "d405.db3", n_frames=10, serial="000000000405")
    with XL430Emulator() as emu, NatNetServer() as srv:
        rig = tmp_path / "lab.toml"
        rig.write_text(
            f"""
name = "emulated-lab"
kind = "hardware"
[devices.gripper]
driver = "dynamixel"
port = "{emu.port}"
latency_timer_ms = 100
[devices.pose]
driver = "optitrack"
command_port = {srv.command_port}
[devices.camera]
driver = "realsense"
serial = "000000000405"
playback_file = "{recording}"
[devices.arm]
driver = "franky"
ip = "{_unused_loopback()}"
reachability_timeout_s = 0.5
[devices.tactile]
driver = "gelsight_mini"
by_id_dir = "{tmp_path / "no-v4l"}"
"""
        )
        rc = doctor(["--rig", str(rig), "--json"])
        report = _last_json(capsys.readouterr().out)
        assert rc == 1 and report["ok"] is False and report["rig"] == "emulated-lab"
        dev = report["devices"]
        assert dev["gripper"]["state"] == "ok" and dev["gripper"]["sample"]["torque_enabled"] is True
        assert emu.register("torque_enable") == 0  # the doctor disconnected: torque is off again
        assert dev["pose"]["state"] == "ok" and dev["pose"]["sample"]["tracked"] is True
        assert dev["camera"]["state"] == "ok" and dev["camera"]["sample"]["image_shape"] == [480, 848, 3]
        assert dev["arm"]["state"] == "connect_failed" and "FCI is activated" in dev["arm"]["message"]
        assert dev["tactile"]["state"] == "connect_failed" and dev["tactile"]["message"]

        # a bad setting is reported for that device only
        rig.write_text(gripper_rig(emu.port, "x") + '[devices.pose]\ndriver = "optitrack"\nserver = "1.2.3.4"\n')
        rc = doctor(["--rig", str(rig), "--json"])
        report = _last_json(capsys.readouterr().out)
        assert report["devices"]["pose"]["state"] == "config_error" and "server" in report["devices"]["pose"]["message"]
        assert report["devices"]["gripper"]["state"] == "ok"
        assert rc == 1


def test_doctor_all_ok_exits_zero(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with XL430Emulator() as emu:
        rig = tmp_path / "g.toml"
        rig.write_text(gripper_rig(emu.port))
        assert doctor(["--rig", str(rig), "--json"]) == 0
        assert _last_json(capsys.readouterr().out)["ok"] is True


def test_calibrate_needs_the_devices(tmp_path: Path) -> None:
    with XL430Emulator() as emu:
        rig = tmp_path / "g.toml"
        rig.write_text(gripper_rig(emu.port))
        with pytest.raises(ConfigurationError, match="has no camera"):
            cli(["calibrate", "width", "--rig", str(rig), "--yes", "--json"])
        with pytest.raises(ConfigurationError, match="has no arm, pose"):
            cli(["calibrate", "hand-eye", "--rig", str(rig), "--json"])


def test_doctor_on_the_simulated_rig(capsys: pytest.CaptureFixture[str]) -> None:
    assert doctor(["--rig", "sim", "--json"]) == 0
    report = _last_json(capsys.readouterr().out)
    assert report["kind"] == "sim" and set(report["devices"]) == {"camera", "tactile", "pose", "gripper", "arm"}
    assert all(d["state"] == "ok" for d in report["devices"].values())


def test_calibrate_width_on_the_simulated_rig(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The whole chain: sweep the sim gripper, ArUco on rendered wrist images, fit, save."""
    from farm_core.rig.rig import build_rig
    from sim.rig import sim_world

    argv = ["calibrate", "width", "--rig", "sim", "--yes", "--json", "--steps", "8", "--settle", "0.4"]
    assert cli([*argv, "--calibration-dir", str(tmp_path)]) == 0
    out = _last_json(capsys.readouterr().out)
    fitted = out["result"]["width_map"]
    rig = build_rig("sim")
    assert rig.gripper is not None
    true_map = rig.gripper.width_map
    sim_world(rig).close()
    for w in (0.01, 0.04, 0.08):
        assert (true_map.ticks(w) - fitted["ticks_at_zero"]) / fitted["ticks_per_m"] == pytest.approx(w, abs=0.002)
    assert out["result"]["rms_residual_m"] < 0.001
    assert (tmp_path / "width.json").is_file()
