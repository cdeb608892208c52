"""Only-copy files are replaced whole: a failed write leaves the old file and no temporary behind."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from farm_core.atomic_files import write_json_atomic, write_text_atomic


def test_a_write_replaces_the_file_whole_and_a_failed_one_leaves_the_old(tmp_path: Path) -> None:
    path = tmp_path / "summary.json"
    write_json_atomic(path, {"success_rate": 0.8})
    assert json.loads(path.read_text()) == {"success_rate": 0.8} and path.read_text().endswith("\n")
    with pytest.raises(ValueError):
        write_json_atomic(path, {"w1_n": math.nan})  # not JSON: refused before anything is written
    with pytest.raises(TypeError):
        write_json_atomic(path, {"when": object()})
    assert json.loads(path.read_text()) == {"success_rate": 0.8}
    write_json_atomic(path, {"w1_n": math.nan}, allow_nan=True)
    assert math.isnan(json.loads(path.read_text())["w1_n"])
    write_text_atomic(path, "plain")
    assert path.read_text() == "plain"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]  # no temporary left


def test_a_write_into_a_missing_folder_fails_and_creates_nothing(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        write_text_atomic(tmp_path / "gone" / "x.json", "{}")
    assert list(tmp_path.iterdir()) == []
