"""`farm force estimate`, `farm force train` and `farm bench feats` through the CLI entry point."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import cv2
import pytest

from app.bench import feats as feats_bench
from app.cli.main import main
from farm_core.force.estimator import SIM_WEIGHTS, ForceEstimator


def _last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def test_estimate_prints_totals_and_writes_picture(
    gelsight_fixtures: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "force.png"
    rc = main(
        ["force", "estimate", "--image", str(gelsight_fixtures / "cuboid_10-2-284.png"), "--out", str(png), "--json"]
    )
    assert rc == 0
    res = _last_json(capsys.readouterr().out)
    assert set(res) >= {"fx_n", "fy_n", "fz_n"} and res["fz_n"] < -1.0
    pic = cv2.imread(str(png))
    assert pic is not None and pic.shape == (240, 1280, 3)


def test_estimate_with_feats_norm_and_bad_weights(
    gelsight_fixtures: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    rc = main(
        [
            "force",
            "estimate",
            "--image",
            str(gelsight_fixtures / "nocontact_rgb.png"),
            "--weights",
            str(bad),
            "--norm",
            str(gelsight_fixtures / "normalization_08042025_122519.npy"),
            "--json",
        ]
    )
    assert rc == 2
    assert "weights-only torch state dict" in capsys.readouterr().err


def test_train_command_writes_a_loadable_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(
        [
            "force",
            "train",
            "--out",
            str(tmp_path),
            "--samples",
            "4",
            "--steps",
            "2",
            "--batch-size",
            "2",
            "--eval-samples",
            "2",
            "--time-limit-s",
            "0",
            "--shear-samples",
            "10",
            "--json",
        ]
    )
    assert rc == 0
    res = _last_json(capsys.readouterr().out)
    assert res["marker_shear"].startswith(("fitted on 10", "not fitted"))  # two steps may not see a press yet
    assert res["steps_done"] == 2 and "fz_mae_n" in res["heldout"] and "cell_rmse_n" in res["heldout"]
    assert res["heldout_nominal"]["appearance"] == "nominal" and res["heldout_nominal"]["samples"] == 2
    assert res["heldout"]["fz_mae_floor_n"] >= 0 and 0 < res["heldout"]["fz_mae_floor_fraction"] < 0.1
    cfg = json.loads((tmp_path / "sim_feats.json").read_text())
    assert set(cfg["normalization"]) == {"grid_x", "grid_y", "grid_z"}
    assert set(cfg["input_transform"]) == {"cell_aligned_highpass"}  # the default stage, as shipped
    ForceEstimator.load(tmp_path / "sim_feats.safetensors", backend="eager")
    first = {name: (tmp_path / name).read_bytes() for name in ("sim_feats.safetensors", "sim_feats.json")}
    # a continuation from those weights, in their own folder, keeps the run that made them, so the chain can
    # be reproduced, and moves them aside instead of writing over them
    more = tmp_path
    args = ["force", "train", "--init", str(tmp_path / "sim_feats.safetensors"), "--out", str(more)]
    args += ["--samples", "4", "--steps", "1", "--batch-size", "2", "--eval-samples", "2", "--time-limit-s", "0"]
    args += ["--shear-samples", "10"]
    args += ["--channel-weights", "0.02", "0.02", "1", "--total-weight", "1", "--fresh-per-step", "2"]
    assert main([*args, "--json"]) == 0
    moved = Path(_last_json(capsys.readouterr().out)["earlier_weights_moved_to"])
    assert moved.parent == tmp_path / "previous-runs"
    assert {name: (moved / name).read_bytes() for name in first} == first
    chained = json.loads((more / "sim_feats.json").read_text())["training"]
    assert chained["config"]["channel_weights"] == [0.02, 0.02, 1.0] and chained["config"]["total_weight"] == 1.0
    assert chained["config"]["fresh_per_step"] == 2
    assert chained["init"] == str(moved / "sim_feats.safetensors")  # where the init weights are now
    assert chained["init_training"]["steps_done"] == 2 and "fz_mae_n" in chained["init_heldout"]
    assert json.loads((more / "sim_feats.json").read_text())["input_transform"] == cfg["input_transform"]


def test_train_refuses_a_position_code_without_the_highpass_stage(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "new"
    rc = main(["force", "train", "--out", str(out), "--position-code", "40", "--json"])
    assert rc == 2 and "--input-stage highpass" in capsys.readouterr().err
    assert not out.exists()  # refused before anything is written


def test_train_refuses_more_fresh_samples_per_step_than_the_batch(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "new"
    rc = main(["force", "train", "--out", str(out), "--batch-size", "4", "--fresh-per-step", "5", "--json"])
    assert rc == 2 and "--fresh-per-step" in capsys.readouterr().err
    assert not out.exists()  # refused before the pilot draw, and before the folder is made


def test_evaluate_reports_the_errors_and_their_floor(capsys: pytest.CaptureFixture[str]) -> None:
    """Held-out errors of the shipped weights on fresh samples; the floor is lower for the rig's own look,
    where the lights' gain is known."""
    floors = {}
    for look in ("randomised", "nominal"):
        rc = main(["force", "evaluate", "--samples", "4", "--seed", "77", "--look", look, "--json"])
        assert rc == 0
        res = _last_json(capsys.readouterr().out)
        assert res["samples"] == 4 and res["appearance"] == look and res["weights"] == str(SIM_WEIGHTS)
        assert res["fz_mae_n"] >= 0 and set(res["cell_rmse_n"]) == {"shear_x", "shear_y", "normal_z"}
        floors[look] = res["fz_mae_floor_fraction"]
    assert 0 < floors["nominal"] < floors["randomised"]
    with pytest.raises(SystemExit) as refused:
        main(["force", "evaluate", "--samples", "0", "--json"])
    assert refused.value.code == 2 and "--samples" in capsys.readouterr().err


@pytest.mark.parametrize(
    "option",
    [
        ["--shear-samples", "5"],
        ["--eval-samples", "0"],
        ["--threads", "0"],
        ["--steps", "0"],
        ["--batch-size", "-1"],
        ["--time-limit-s", "-1"],
        ["--samples", "many"],
    ],
)
def test_train_refuses_numbers_out_of_range_before_it_starts(
    option: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each of these was accepted before and failed only after the training (the shear fit, the held-out
    evaluation) or inside torch, with the weights already written or a traceback."""
    out = tmp_path / "new"
    with pytest.raises(SystemExit) as refused:
        main(["force", "train", "--out", str(out), *option, "--json"])
    assert refused.value.code == 2 and f"argument {option[0]}" in capsys.readouterr().err
    assert not out.exists()


def test_train_refuses_init_weights_that_are_not_there(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "new"
    rc = main(["force", "train", "--out", str(out), "--init", str(tmp_path / "missing.safetensors"), "--json"])
    assert rc == 2 and "--init" in capsys.readouterr().err
    assert not out.exists()


def test_calibrate_shear_refuses_an_empty_evaluation_and_leaves_the_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    weights = tmp_path / SIM_WEIGHTS.name
    shutil.copy(SIM_WEIGHTS, weights)
    shutil.copy(SIM_WEIGHTS.with_suffix(".json"), weights.with_suffix(".json"))
    before = weights.with_suffix(".json").read_bytes()
    for option in (["--eval-samples", "0"], ["--samples", "3"]):
        with pytest.raises(SystemExit) as refused:
            main(["force", "calibrate-shear", "--weights", str(weights), *option, "--json"])
        assert refused.value.code == 2 and f"argument {option[0]}" in capsys.readouterr().err
    assert weights.with_suffix(".json").read_bytes() == before  # the shear fit was not rewritten


def test_train_refuses_channel_weights_that_weigh_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "new"
    rc = main(["force", "train", "--out", str(out), "--channel-weights", "0", "0", "0", "--json"])
    assert rc == 2 and "--channel-weights" in capsys.readouterr().err
    assert not out.exists()


def test_bench_reports_speed_and_deviation(gelsight_fixtures: Path) -> None:
    ns = argparse.Namespace(
        threads=2,
        iters=2,
        warmup=1,
        weights=str(SIM_WEIGHTS),
        backends="eager,jit,openvino",
        fixtures=str(gelsight_fixtures),
    )
    res = feats_bench.run(ns)
    # eager runs the windowed network; the reference is the whole network: the same up to float rounding
    assert res["cpu"]["eager"]["windowed"] is True and res["cpu"]["eager"]["max_rel_dev"] <= 1e-3
    assert res["cpu"]["jit"]["within_1pct"] is True and res["cpu"]["openvino"]["within_1pct"] is True
    assert res["ms_per_frame"] > 0 and res["fastest_within_1pct"] in ("eager", "jit", "openvino")
    whole = res["default_backend_whole_network"]
    assert whole["windowed"] is False and whole["within_1pct"] is True and whole["ms_per_frame_network"] > 0
    assert res["cpu"]["openvino"]["ms_per_frame_marker_shear"] > 0  # the shipped weights read shear from dots
    # the reference computations, timed in the same run, give this machine's speed against the target's
    ref = res["issue_reference"]
    assert set(ref["ms_here"]) == set(ref["ms_in_issue"]) == {"eager", "channels_last"}
    assert ref["machine_factor"] == pytest.approx(ref["ms_here"]["channels_last"] / 14.5, rel=1e-2)
    assert ref["target_ms_at_machine_factor"] == pytest.approx(10.0 * ref["machine_factor"], rel=1e-2)
