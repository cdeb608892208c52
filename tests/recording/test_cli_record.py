"""`farm record` with the scripted expert, then `farm dataset build` and `export-lerobot`, end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli.main import main
from farm_core.datasets.store import open_dataset
from farm_core.recording import channels as ch
from farm_core.recording import read_episode, read_meta
from farm_core.recording.episode import EpisodeMeta


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, dict]:
    rc = main(argv)
    out = capsys.readouterr().out.strip().splitlines()
    return rc, json.loads(out[-1])


def _check_expert_episode(eps: Path, res: dict) -> EpisodeMeta:
    """The one expert episode ``farm record`` reported in ``res``: complete, cut at the time limit, every
    stream at its rate without drops, the width's provenance in episode.json and agreeing with the motor's;
    returns its metadata."""
    ep = res["episodes"][0]
    assert ep["status"] == "complete" and ep["failure"] == "cut" and ep["save_ms"] < 1000
    for name, rate in (("camera", 30), ("tactile", 25), ("pose", 120), ("gripper", 50), ("width", 30)):
        st = ep["streams"][name]
        assert st["dropped_frames"] == 0 and abs(st["count"] - 1.0 * rate) <= 2, (name, st)
    assert ep["streams"]["targets/expert"]["count"] == 25
    folder = eps / ep["episode_id"]
    meta = read_meta(folder)
    assert meta.operator == "expert" and meta.notes["seed"] == 0
    # what measured the width is in episode.json
    assert meta.derived["width"]["method"] == "ArUco markers" and meta.derived["width"]["marker_size_m"] > 0
    if "force" in ep["streams"]:
        assert meta.derived["force"]["weights"] == "sim_feats.safetensors" and meta.derived["force"]["weights_blake2b"]
    data = read_episode(folder)
    cam = data.stream(ch.TOPIC_CAMERA)
    assert cam.image(0).shape == (480, 848, 3)
    width = data.stream(ch.TOPIC_WIDTH).fields["width_m"]
    grip = data.stream(ch.TOPIC_GRIPPER)
    # the ArUco width measured while recording agrees with the motor's width (both see the same fingers)
    assert abs(float(width[-1]) - float(grip.fields["width_m"][-1])) < 0.004
    if "force" not in ep["streams"]:
        assert any(m.startswith("force:") for m in res["missing"])
    return meta


def _check_force_provenance(ds: Path, eps: Path) -> None:
    """The dataset ``ds`` built from episodes ``eps`` keeps which weights estimated the recorded force, so an
    evaluation that estimates the rollouts' force with other weights (or another shear gain) says so."""
    from farm_core.eval.demos import demo_context, force_estimator_mismatch

    recorded = demo_context(ds).force_estimator
    if recorded is not None:
        assert force_estimator_mismatch(recorded, dict(recorded)) is None
        other = {**recorded, "weights": "retrained.safetensors", "weights_blake2b": "0" * 32}
        assert "retrained.safetensors" in str(force_estimator_mismatch(recorded, other))
        recalibrated = {**recorded, "config_blake2b": "1" * 32}  # same network, another shear gain
        assert force_estimator_mismatch(recorded, recalibrated) is not None
        assert demo_context(eps).force_estimator == recorded  # the raw episodes say the same
        from farm_core.eval.feats import rollout_force_estimator

        assert force_estimator_mismatch(recorded, rollout_force_estimator()) is None  # both the shipped weights
    assert force_estimator_mismatch(None, {"weights_blake2b": "x"}) is None


def test_record_expert_then_build_and_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    eps = tmp_path / "episodes"
    rc, res = _run(
        [
            "record",
            "--rig",
            "sim",
            "--task",
            "plant",
            "--episodes",
            "1",
            "--operator",
            "expert",
            "--out",
            str(eps),
            "--max-seconds",
            "1.0",
            "--keep-failed",
            "--json",
        ],
        capsys,
    )
    assert rc == 0 and res["n_episodes"] == 1 and res["task"] == "plant"
    meta = _check_expert_episode(eps, res)

    rc, built = _run(
        [
            "dataset",
            "build",
            "--variant",
            "farm",
            "--episodes",
            str(eps),
            "--out",
            str(tmp_path / "ds"),
            "--no-trim",
            "--json",
        ],
        capsys,
    )
    assert rc == 0 and built["n_episodes"] == 1 and built["episodes"][0]["sources"]["width"] == "aruco"
    ds = open_dataset(tmp_path / "ds")
    assert ds.n_steps == built["n_steps"] >= 22
    assert ds.source_episodes[0]["derived"] == meta.derived  # the dataset keeps what computed force and width
    _check_force_provenance(tmp_path / "ds", eps)
    rc, exported = _run(
        ["dataset", "export-lerobot", "--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "lr"), "--json"],
        capsys,
    )
    assert rc == 0 and exported["frames"] == ds.n_steps
    assert (tmp_path / "lr/videos/observation.force_image/chunk-000/file-000.mp4").is_file()
    rc, info = _run(["dataset", "info", "--dataset", str(tmp_path / "ds"), "--json"], capsys)
    assert (
        rc == 0 and info["n_steps"] == ds.n_steps and info["variant"] == "farm" and info["sync"]["trim_idle"] is False
    )
    # bad input through the CLI: a clear error and exit code 2, nothing written
    rc = main(
        [
            "dataset",
            "build",
            "--variant",
            "farm",
            "--episodes",
            str(tmp_path / "none"),
            "--out",
            str(tmp_path / "x"),
            "--json",
        ]
    )
    assert rc == 2 and "no recorded episodes" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_record_a_person_in_real_time(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A non-expert operator records for --seconds on the rig running in real time."""
    rc, res = _run(
        [
            "record",
            "--rig",
            "sim",
            "--task",
            "grape",
            "--episodes",
            "1",
            "--operator",
            "alice",
            "--seconds",
            "1.0",
            "--out",
            str(tmp_path),
            "--json",
        ],
        capsys,
    )
    assert rc == 0 and res["n_episodes"] == 1 and res["operator"] == "alice"
    ep = res["episodes"][0]
    assert ep["status"] == "complete" and ep["save_ms"] < 1000
    for name in ("camera", "tactile", "pose", "gripper", "arm"):
        assert ep["streams"][name]["count"] > 0 and ep["streams"][name]["dropped_frames"] == 0, name
    assert read_meta(tmp_path / ep["episode_id"]).operator == "alice"
