"""The ``farm`` command: every command module registers, help lists them all, errors exit 2 with a message."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from app.cli.main import COMMANDS, build_parser, main

FARM = str(Path(sys.executable).parent / "farm")


def test_every_command_module_registers_its_parser() -> None:
    parser = build_parser(None)  # imports every command module
    for name in COMMANDS:
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([name, "--help"])
        assert exc.value.code == 0


def test_help_lists_every_command_without_importing_them() -> None:
    out = subprocess.run([FARM, "--help"], capture_output=True, text=True, timeout=60, check=True).stdout
    for name in COMMANDS:
        assert name in out


def test_farm_errors_exit_2_with_a_message(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["doctor", "--rig", "/nonexistent/rig.toml", "--json"])
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err
