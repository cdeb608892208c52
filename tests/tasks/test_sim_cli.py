"""``farm sim run`` end to end: the JSON report, the video, and a clear error for a missing checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v2 as imageio
import pytest

from app.cli.main import main


def test_sim_run_reports_json_and_writes_a_video(capsys: pytest.CaptureFixture[str], artifacts_dir: Path) -> None:
    video = artifacts_dir / "sim_grape_expert_binary.gif"
    rc = main(
        [
            "sim",
            "run",
            "--task",
            "grape",
            "--policy",
            "expert-binary",
            "--episodes",
            "2",
            "--seed",
            "1000",
            "--render",
            str(video),
            "--render-size",
            "160",
            "120",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["task"] == "grape" and out["policy"] == "expert-binary" and out["episodes"] == 2
    assert out["success_rate"] == 0.0 and out["failures"] == {"crushed": 2}
    assert [o["seed"] for o in out["outcomes"]] == [1000, 1001]
    for o in out["outcomes"]:
        assert set(o) >= {"success", "failure", "peak_force_n", "duration_s"}
        assert o["peak_force_n"] > 2.5 and 0 < o["duration_s"] < 16
    frames = imageio.mimread(video)
    assert len(frames) > 20
    assert frames[0].shape[1] == 160  # wrist | scene side by side, at half size in the GIF


def test_unknown_checkpoint_fails_clearly(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rc = main(["sim", "run", "--task", "screw", "--policy", str(tmp_path / "nope"), "--json"])
    assert rc == 2
    assert "checkpoint" in capsys.readouterr().err
