"""The rig file format: sim built-in, per-device drivers, and errors that name the field."""

from __future__ import annotations

from pathlib import Path

import pytest

from farm_core.errors import ConfigurationError
from farm_core.rig.config import load_rig_config, parse_rig_config


def test_sim_is_builtin() -> None:
    cfg = load_rig_config("sim")
    assert cfg.kind == "sim"
    assert cfg.name == "sim"


def test_hardware_rig_parses(tmp_path: Path) -> None:
    path = tmp_path / "lab.toml"
    path.write_text('name = "lab"\nkind = "hardware"\n[devices.gripper]\ndriver = "dynamixel"\nport = "/dev/ttyUSB0"\n')
    cfg = load_rig_config(path)
    assert cfg.devices["gripper"].driver == "dynamixel"
    assert cfg.devices["gripper"].settings() == {"port": "/dev/ttyUSB0"}


def test_unknown_top_level_field_is_named() -> None:
    with pytest.raises(ConfigurationError, match="colour"):
        parse_rig_config({"name": "x", "colour": "red"})


def test_unknown_device_kind_is_named() -> None:
    with pytest.raises(ConfigurationError, match=r"devices\.lidar"):
        parse_rig_config({"name": "x", "kind": "hardware", "devices": {"lidar": {"driver": "x"}}})


def test_invalid_kind_is_named() -> None:
    with pytest.raises(ConfigurationError, match="kind"):
        parse_rig_config({"name": "x", "kind": "quantum"})


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="does not exist"):
        load_rig_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigurationError, match="not valid TOML"):
        load_rig_config(bad)
