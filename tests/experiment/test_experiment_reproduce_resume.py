"""``farm reproduce``'s pipeline resumes after an interruption: finished stages are skipped, the rest run."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

import farm_core.policy.train  # noqa: F401  (before any MuJoCo render: see preload_policy_stack)
from farm_core.errors import ConfigurationError
from farm_core.eval.experiment import StageStore, get_profile, run_experiment
from farm_core.eval.publish import ResultsStore, publishing_hook

#: one task, two variants, one 1.2 s demonstration, two training steps, one 0.2 s rollout
TINY = replace(
    get_profile("smoke"),
    name="tiny",
    tasks=("grape",),
    variants=("farm", "vision-only"),
    demos_per_task=1,
    demo_max_s=1.2,
    train_steps=2,
    train_batch_size=4,
    rollouts=1,
    rollout_max_s=0.2,
)


class Interrupt(KeyboardInterrupt):
    pass


def test_reproduce_resumes_after_interruption(tmp_path: Path) -> None:
    from sim.evaluation import SimBackend

    torch.set_num_threads(1)
    out = tmp_path / "exp"
    backend = SimBackend(device="cpu")
    seen: list[tuple[str, str]] = []

    def interrupt_after_first_training(name: str, status: str) -> None:
        seen.append((name, status))
        if name == "train/grape/farm":
            raise Interrupt

    with pytest.raises(Interrupt):
        run_experiment(TINY, out, backend, device="cpu", on_stage=interrupt_after_first_training)
    first = ["record/grape", "build/grape/farm", "train/grape/farm"]
    assert seen == [(n, "ran") for n in first]
    manifest = json.loads((out / "manifest.json").read_text())
    assert [n for n, s in manifest["stages"].items() if s["status"] == "done"] == first
    assert not (out / "results.json").exists()
    markers = {n: (out / "stages" / f"{n.replace('/', '__')}.json").stat().st_mtime_ns for n in first}
    # leftovers of a stage that was under way when the run stopped are discarded on resume
    partial = out / "eval" / "grape" / "farm"
    partial.mkdir(parents=True)
    (partial / "half-written.json").write_text("{")

    res = run_experiment(TINY, out, backend, device="cpu")
    assert res.skipped == first
    assert res.ran == [
        "eval/grape/farm",
        "build/grape/vision-only",
        "train/grape/vision-only",
        "eval/grape/vision-only",
    ]
    assert not (partial / "half-written.json").exists()
    for n, mtime in markers.items():
        assert (out / "stages" / f"{n.replace('/', '__')}.json").stat().st_mtime_ns == mtime, n
    doc = json.loads((out / "results.json").read_text())
    assert [(r["task"], r["variant"]) for r in doc["results"]] == [("grape", "farm"), ("grape", "vision-only")]
    for r in doc["results"]:
        assert set(r) >= {"task", "variant", "success_rate", "ci95", "w1_n"}
        assert r["success_rate"] in (0.0, 1.0) and len(r["ci95"]) == 2
    assert doc["results"][0]["w1_n"] is not None  # W1 against the recorded demonstration's force
    report = (out / "report.md").read_text()
    assert "| grape |" in report and "(95)" in report and "(0)" in report  # the paper's numbers beside ours
    assert (out / "plots" / "success_rates.png").stat().st_size > 0

    again = run_experiment(TINY, out, backend, device="cpu")
    assert again.ran == [] and len(again.skipped) == 7
    assert again.results == res.results

    with pytest.raises(ConfigurationError, match="another profile"):
        run_experiment(replace(TINY, rollouts=2), out, backend, device="cpu")


def test_restart_discards_only_an_experiment_folder(tmp_path: Path) -> None:
    """``--restart`` pointed at a folder that is not an experiment's leaves its datasets alone."""
    from farm_core.eval.experiment import EXPERIMENT_FORMAT, reset_experiment

    lab = tmp_path / "lab-data"
    (lab / "datasets" / "7").mkdir(parents=True)
    (lab / "datasets" / "7" / "dataset.zarr").write_text("someone's dataset")
    with pytest.raises(ConfigurationError, match="not a `farm reproduce` folder"):
        reset_experiment(lab)
    assert (lab / "datasets" / "7" / "dataset.zarr").read_text() == "someone's dataset"
    exp = tmp_path / "exp"
    (exp / "datasets").mkdir(parents=True)
    (exp / "notes.txt").write_text("mine")
    (exp / "manifest.json").write_text(json.dumps({"format": EXPERIMENT_FORMAT}))
    reset_experiment(exp)
    assert not (exp / "datasets").exists() and not (exp / "manifest.json").exists()
    assert (exp / "notes.txt").read_text() == "mine"  # other files are left alone
    reset_experiment(tmp_path / "empty")  # nothing there: nothing to refuse


#: the cpu profile's pipeline at the smallest size: every task, the FARM variant, two training steps of the
#: cpu preset's network, one rollout on the deployment path (runner mode, measured chunk latency)
TINY_CPU = replace(
    get_profile("cpu"),
    name="tiny-cpu",
    variants=("farm",),
    demos_per_task=1,
    demo_max_s=1.2,
    train_steps=2,
    train_batch_size=4,
    rollouts=1,
    rollout_max_s=0.3,
)


def test_the_cpu_profile_trains_and_rolls_out_every_task_and_resumes(tmp_path: Path) -> None:
    from sim.evaluation import SimBackend

    torch.set_num_threads(1)
    assert TINY_CPU.train_preset == "cpu" and TINY_CPU.eval_mode == "runner" and TINY_CPU.eval_latency_s is None
    out = tmp_path / "exp"
    backend = SimBackend(device="cpu")

    def interrupt_after_the_plant_policy(name: str, status: str) -> None:
        if name == "train/plant/farm":
            raise Interrupt

    with pytest.raises(Interrupt):
        run_experiment(TINY_CPU, out, backend, device="cpu", on_stage=interrupt_after_the_plant_policy)
    results = tmp_path / "repo" / "results" / "sim-cpu"
    readme = tmp_path / "repo" / "README.md"
    readme.parent.mkdir()
    readme.write_text("# Lab\n\n<!-- results:sim-tiny-cpu:begin -->\nold\n<!-- results:sim-tiny-cpu:end -->\nafter\n")
    store = ResultsStore(results, TINY_CPU, "farm reproduce --profile tiny-cpu")
    shipped = tmp_path / "repo" / "shipped"
    res = run_experiment(
        TINY_CPU,
        out,
        backend,
        device="cpu",
        on_stage=publishing_hook(store, out, readme, lambda _m: None, ship=True, shipped_root=shipped),
    )
    assert res.skipped == ["record/plant", "build/plant/farm", "train/plant/farm"]
    assert [r["task"] for r in res.results] == ["plant", "grape", "screw"]
    for task in ("plant", "grape", "screw"):
        ev = json.loads((out / "eval" / task / "farm" / "evaluation.json").read_text())
        assert ev["n"] == 1 and len(ev["outcomes"]) == 1  # the rollout ran to its end
        assert ev["mode"] == "runner" and ev["latency"] == "measured"
        assert 0 < ev["latency_s"] < 30
        cfg = json.loads((out / "train" / task / "farm" / "checkpoints" / "step-0000002" / "config.json").read_text())
        assert cfg["policy"]["norm_min_range"] > 0 and cfg["policy"]["crop_is_random"] is False

    # what the repository now holds: every policy, the summary, the plots, the README's table
    doc = json.loads((results / "results.json").read_text())
    assert [(r["task"], r["variant"]) for r in doc["results"]] == [(t, "farm") for t in ("plant", "grape", "screw")]
    assert all(r["success_rate"] in (0.0, 1.0) and len(r["ci95"]) == 2 for r in doc["results"])
    assert doc["command"] == "farm reproduce --profile tiny-cpu" and doc["machine"]["cpus"] >= 1
    assert (results / "plots" / "success_rates.png").stat().st_size > 0
    assert (results / "plots" / "screw_force_ecdf.png").stat().st_size > 0
    text = readme.read_text()
    assert "old" not in text and text.endswith("<!-- results:sim-tiny-cpu:end -->\nafter\n")
    assert "| grape | **" in text and "(95)" in text and "W1 on screw (N)" in text

    # each task's FARM policy ships, with the record of how it was trained and how it did
    from farm_core.policy.shipped import list_shipped

    ships = {p.name: p for p in list_shipped(shipped)}
    assert sorted(ships) == ["farm-grape", "farm-plant", "farm-screw"]
    record = json.loads((ships["farm-grape"].path / "training.json").read_text())
    assert record["evaluation"]["n"] == 1 and record["command"] == "farm reproduce --profile tiny-cpu"

    # a fresh machine with only the repository: nothing is recorded, trained or evaluated again
    fresh = tmp_path / "fresh"
    stages = StageStore(fresh, TINY_CPU)
    stages.open()
    marked = store.mark_published(stages)
    assert len(marked) == 12  # record, build, train, eval of each task
    again = run_experiment(TINY_CPU, fresh, backend, device="cpu")
    assert again.ran == [] and not (fresh / "demos").exists() and not (fresh / "train").exists()
