"""The emulated rig file, and ``farm doctor`` and ``farm record`` on it: every real driver against its
running emulator, each command in a process of its own (libfranka's threads outlive the robot object, see
tests/devices/franky_sim_check.py)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from farm_core.errors import ConfigurationError
from farm_core.rig import build_rig
from farm_core.rig.config import load_rig_config, parse_rig_config
from farm_core.rig.emulated import EMULATED_DRIVERS, FCI_PORT, emulator_settings
from tests.emulated_rig import REPO, emulated_rig_file


def test_emulated_names_the_repositorys_rig_file_with_every_device() -> None:
    cfg = load_rig_config("emulated")
    assert cfg.kind == "hardware" and cfg.name == "emulated"
    assert {k: d.driver for k, d in cfg.devices.items()} == EMULATED_DRIVERS
    settings = emulator_settings(cfg)
    assert settings.episode is None and settings.max_playback_s == 10.0
    with pytest.raises(ConfigurationError, match="runs on emulators: start them first"):
        build_rig(cfg)  # its devices have no ports or addresses until the emulators run


def test_bad_emulator_tables_are_refused_naming_the_field() -> None:
    devices = {"gripper": {"driver": "dynamixel"}}
    with pytest.raises(ConfigurationError, match=r"emulators\.bogus"):
        parse_rig_config({"name": "e", "kind": "hardware", "devices": devices, "emulators": {"bogus": 1}})
    with pytest.raises(ConfigurationError, match=r"emulators\.arm_host"):
        parse_rig_config({"name": "e", "kind": "hardware", "devices": devices, "emulators": {"arm_host": "10.0.0.2"}})
    with pytest.raises(ConfigurationError, match="kind = 'hardware'"):
        parse_rig_config({"name": "e", "kind": "sim", "emulators": {}})
    own = parse_rig_config(
        {"name": "e", "kind": "hardware", "devices": {"gripper": {"driver": "my.module:Gripper"}}, "emulators": {}}
    )
    with pytest.raises(ConfigurationError, match="has no emulator"):
        emulator_settings(own)


def _fci_port_free(host: str) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, FCI_PORT))
        except OSError:
            return False
    return True


def test_doctor_checks_every_driver_against_its_emulator(emulated_source_episode: Path, tmp_path: Path) -> None:
    rig = emulated_rig_file(tmp_path, emulated_source_episode)
    argv = [sys.executable, "-m", "app.cli.main", "doctor", "--rig", str(rig), "--timeout", "60", "--json"]
    env = dict(os.environ, MUJOCO_GL="egl", FARM_DATA_DIR=str(tmp_path / "data"))
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=REPO, env=env)
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert proc.returncode == 0, (report, proc.stderr[-3000:])
    assert report["ok"] is True and report["kind"] == "hardware"
    devices = report["devices"]
    assert {k: d["driver"] for k, d in devices.items()} == EMULATED_DRIVERS
    assert all(d["state"] == "ok" for d in devices.values()), devices
    assert devices["camera"]["sample"]["image_shape"] == [120, 212, 3]  # the episode's wrist frames
    assert devices["tactile"]["sample"]["image_shape"] == [240, 320, 3]
    assert devices["pose"]["sample"]["tracked"] is True
    assert devices["gripper"]["sample"]["present_position_ticks"] == 700  # the emulator's power-up position
    assert devices["arm"]["sample"]["error"] is None
    emulators = report["emulators"]
    assert emulators["episode"] == str((emulated_source_episode / "episode.mcap").resolve())
    assert emulators["arm_host"].startswith("127.0.0.") and emulators["gripper_port"].startswith("/dev/pts/")
    # the command stopped what it started: franky-sim's FCI port and the emulated motor's pty are gone
    assert _fci_port_free(emulators["arm_host"])
    assert not Path(emulators["gripper_port"]).exists()
    logs = tmp_path / "data" / "emulated" / "logs"
    assert "Connect to the server" in (logs / "franky_sim.log").read_text()


def test_record_writes_a_persons_episode_with_force_from_the_emulated_rig(
    emulated_source_episode: Path, tmp_path: Path
) -> None:
    rig = emulated_rig_file(tmp_path, emulated_source_episode, max_playback_s=10.0)
    out = tmp_path / "episodes"
    argv = [sys.executable, "-m", "app.cli.main", "record", "--rig", str(rig), "--task", "grape"]
    argv += ["--operator", "alice", "--seconds", "5", "--out", str(out), "--json"]
    env = dict(os.environ, MUJOCO_GL="egl", FARM_DATA_DIR=str(tmp_path / "data"))
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=REPO, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["rig"] == "emulated" and summary["n_episodes"] == 1
    streams = summary["episodes"][0]["streams"]
    assert {"camera", "tactile", "pose", "gripper", "arm", "force"} <= set(streams), streams
    assert all(streams[k]["count"] > 0 for k in ("camera", "tactile", "pose", "gripper", "arm", "force"))


def test_the_estop_benchmark_times_torque_off_and_the_arm_at_rest(
    emulated_source_episode: Path, tmp_path: Path
) -> None:
    rig = emulated_rig_file(tmp_path, emulated_source_episode)
    argv = [sys.executable, "-m", "app.cli.main", "bench", "estop", "--rig", str(rig), "--trials", "2", "--json"]
    env = dict(os.environ, MUJOCO_GL="egl", FARM_DATA_DIR=str(tmp_path / "data"))
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=REPO, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["bench"] == "estop" and report["target_ms"] == 50.0 and len(report["trials"]) == 2
    for trial in report["trials"]:
        # the motor's own register went to torque off and the arm came to rest within the watch
        assert trial["torque_off_ms"] is not None and trial["arm_rest_ms"] is not None, trial
        assert 0.0 <= trial["answer_ms"] <= trial["torque_off_ms"] + 1e3
        assert trial["arm_travel_mm"] >= 0.0
    assert isinstance(report["meets_target"], bool)
