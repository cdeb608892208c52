"""The paper's whole experiment (``farm reproduce``), free of simulator imports.

:func:`run_experiment` records expert demonstrations per task, builds the four variant datasets, trains
twelve policies, evaluates each, and writes ``results.json``, ``report.md`` and plots
(:mod:`farm_core.eval.experiment_report`). The ``sim`` package supplies the recording and the evaluation
through the :class:`ExperimentBackend` passed in (:class:`sim.evaluation.SimBackend`). Every stage writes a
marker ``stages/<name>.json`` when it finishes and ``manifest.json`` tracks them all; re-running with the
same profile skips finished stages, redoes an unfinished one from scratch (training resumes from its newest
checkpoint), so an interrupted run continues where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any, Protocol

from farm_core.datasets.images import check_camera_zoom
from farm_core.datasets.schema import VARIANTS, check_variant
from farm_core.errors import ConfigurationError, DataError
from farm_core.eval.evaluation import write_json
from farm_core.eval.experiment_report import (
    PAPER_SUCCESS_PCT,
    PAPER_W1_SCREW_N,
    markdown_report,
    write_experiment_plots,
)
from farm_core.policy.config import POLICY_PRESETS, TRAIN_PRESETS, check_preset
from farm_core.policy.preload import preload_policy_stack

log = logging.getLogger(__name__)

TASKS: tuple[str, ...] = ("plant", "grape", "screw")

#: the manifest format of a ``farm reproduce`` folder
EXPERIMENT_FORMAT = "farm-experiment/1"
#: what an experiment folder holds that ``--restart`` discards
EXPERIMENT_PRODUCTS = ("stages", "demos", "datasets", "train", "eval", "plots")


@dataclass(frozen=True)
class ExperimentProfile:
    """Sizes of one run of the experiment.

    ``demo_max_s``: expert episodes are cut after this much simulated time and kept (None: full episodes,
    only successful ones kept). ``camera_zoom``: the wrist images' centre zoom per task (``farm dataset
    build --camera-zoom``; a task not named: the whole frame). ``train_preset``/``train_steps``/
    ``train_batch_size``: the policy preset and its overrides. ``rollout_max_s``: rollouts are cut (failure
    ``timeout``) after this much simulated time (None: the task's own limit).
    """

    name: str
    tasks: tuple[str, ...] = TASKS
    variants: tuple[str, ...] = VARIANTS
    demos_per_task: int = 30
    demo_max_s: float | None = None
    camera_zoom: Mapping[str, float] = field(default_factory=dict)
    train_preset: str = "paper"
    train_steps: int | None = None
    train_batch_size: int | None = None
    rollouts: int = 20
    rollout_max_s: float | None = None
    seed: int = 0
    eval_seed: int = 1000
    #: how rollouts step: "env" (one action per environment step) or "runner" (the deployment's policy
    #: runner with its dual-mode controller at the tactile rate); ``eval_latency_s`` None: the chunk time
    #: the policy measures on this machine
    eval_mode: str = "env"
    eval_latency_s: float | None = 0.0

    def __post_init__(self) -> None:
        bad_t = [t for t in self.tasks if t not in TASKS]
        if bad_t or not self.tasks:
            raise ConfigurationError(f"profile tasks must be among {', '.join(TASKS)}, got {self.tasks}")
        for v in self.variants:
            check_variant(v)
        if self.demos_per_task < 1 or self.rollouts < 1:
            raise ConfigurationError("a profile needs at least one demonstration per task and one rollout")
        for task, zoom in self.camera_zoom.items():
            if task not in TASKS:
                raise ConfigurationError(f"camera_zoom names an unknown task '{task}'")
            check_camera_zoom(zoom)
        if self.eval_mode not in ("env", "runner"):
            raise ConfigurationError(f"eval_mode must be 'env' or 'runner', got {self.eval_mode!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["tasks"] = list(self.tasks)
        d["variants"] = list(self.variants)
        d["camera_zoom"] = dict(self.camera_zoom)
        return d

    def fingerprint(self) -> str:
        """What a stage's result depends on: every field but the name and which tasks and variants run (a
        run of a subset, ``--tasks``, makes the same stages as the whole profile, so they are shared), and
        the content of its training preset (a preset that changes makes other policies)."""
        d = {k: v for k, v in self.to_dict().items() if k not in ("name", "tasks", "variants")}
        preset = check_preset(self.train_preset)
        d["preset"] = {"policy": POLICY_PRESETS[preset], "train": TRAIN_PRESETS[preset]}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


PROFILES: dict[str, ExperimentProfile] = {
    # the paper: 30 demonstrations per task, the paper's network trained 60k steps, 20 rollouts (a GPU job)
    "paper": ExperimentProfile(name="paper"),
    # the plumbing in minutes on a CPU: 2 short demonstrations, a few training steps, one short rollout
    "smoke": ExperimentProfile(
        name="smoke",
        demos_per_task=2,
        demo_max_s=4.5,  # the screw expert touches the screw after ~3.5 s: W1 on screw has forces to compare
        train_preset="smoke",
        train_steps=8,
        train_batch_size=8,
        rollouts=1,
        rollout_max_s=1.6,
    ),
    # the whole experiment on a 2-core CPU in under 10 hours: more demonstrations than the paper's 30 (the
    # CPU preset's small network needs them, docs/policies.md), wrist images zoomed where the object sits
    # between the fingers (the plant task needs the pot at the frame's edge), its policy preset, 20 rollouts
    # each on the deployment path (the policy runner, FEATS force, ArUco width, this machine's chunk latency)
    "cpu": ExperimentProfile(
        name="cpu",
        demos_per_task=150,
        camera_zoom={"grape": 2.0, "screw": 2.0},
        train_preset="cpu",
        rollouts=20,
        eval_seed=100_000,
        eval_mode="runner",
        eval_latency_s=None,
    ),
}


def get_profile(name: str, **overrides: Any) -> ExperimentProfile:
    if name not in PROFILES:
        raise ConfigurationError(f"unknown profile '{name}' (expected one of {', '.join(PROFILES)})")
    return replace(PROFILES[name], **overrides) if overrides else PROFILES[name]


class ExperimentBackend(Protocol):
    """The simulation side of the experiment (:class:`sim.evaluation.SimBackend` implements it)."""

    def record(self, task: str, n: int, out_dir: Path, seed: int, max_seconds: float | None) -> dict[str, Any]:
        """Record ``n`` expert episodes of ``task`` into ``out_dir`` (created); returns a summary."""
        ...

    def evaluate(
        self,
        checkpoint: Path,
        task: str,
        n: int,
        seed: int,
        out_dir: Path,
        max_duration_s: float | None,
        mode: str = "env",
        latency_s: float | None = 0.0,
    ) -> dict[str, Any]:
        """Evaluate a checkpoint (``farm eval``'s library path); returns :meth:`EvaluationResult.to_dict`."""
        ...


StageHook = Callable[[str, str], None]


class StageStore:
    """Done-markers of an experiment folder: ``stages/<name>.json`` plus ``manifest.json``."""

    def __init__(self, root: Path, profile: ExperimentProfile) -> None:
        self.root = root
        self.profile = profile
        self.dir = root / "stages"
        self.manifest_path = root / "manifest.json"
        self.manifest: dict[str, Any] = {}

    def open(self) -> None:
        """Create or check the manifest: an existing folder must hold a run of the same profile."""
        self.root.mkdir(parents=True, exist_ok=True)
        fp = self.profile.fingerprint()
        if self.manifest_path.is_file():
            try:
                self.manifest = json.loads(self.manifest_path.read_text())
            except json.JSONDecodeError as err:
                raise DataError(f"{self.manifest_path} is damaged ({err}): delete it or use another --out") from err
            if self.manifest.get("fingerprint") != fp:
                raise ConfigurationError(
                    f"{self.root} holds a run of another profile ({self.manifest.get('profile', {}).get('name')}, "
                    f"fingerprint {self.manifest.get('fingerprint')}): use a new --out folder, or --restart to "
                    "discard it"
                )
        else:
            self.manifest = {
                "format": EXPERIMENT_FORMAT,
                "profile": self.profile.to_dict(),
                "fingerprint": fp,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "stages": {},
            }
            self._save()

    def _save(self) -> None:
        write_json(self.manifest_path, self.manifest)

    def _path(self, name: str) -> Path:
        return self.dir / f"{name.replace('/', '__')}.json"

    def done(self, name: str) -> dict[str, Any] | None:
        p = self._path(name)
        if not p.is_file():
            return None
        try:
            doc = json.loads(p.read_text())
        except json.JSONDecodeError:
            return None
        if doc.get("fingerprint") != self.profile.fingerprint():
            return None
        result: dict[str, Any] = doc.get("result", {})
        return result

    def started(self, name: str) -> None:
        self.manifest["stages"][name] = {"status": "running", "started": time.time()}
        self._save()

    def finish(self, name: str, result: dict[str, Any], seconds: float) -> None:
        write_json(
            self._path(name),
            {"stage": name, "fingerprint": self.profile.fingerprint(), "seconds": round(seconds, 3), "result": result},
        )
        self.manifest["stages"][name] = {"status": "done", "seconds": round(seconds, 3)}
        self._save()


@dataclass
class ExperimentResult:
    """What ``farm reproduce`` reports."""

    profile: str
    out: Path
    results: list[dict[str, Any]]
    ran: list[str]
    skipped: list[str]
    seconds: float
    report: Path
    results_path: Path
    plots: list[Path]

    def to_dict(self) -> dict[str, Any]:
        return {
            "profile": self.profile,
            "out": str(self.out),
            "results": self.results,
            "stages": {"ran": self.ran, "skipped": self.skipped},
            "seconds": round(self.seconds, 3),
            "report": str(self.report),
            "results_json": str(self.results_path),
            "plots": [str(p) for p in self.plots],
        }


def train_policy(
    dataset: Path,
    out_dir: Path,
    variant: str,
    preset: str,
    steps: int | None,
    batch_size: int | None,
    device: str | None,
) -> dict[str, Any]:
    """Train one policy with the library trainer (resumes from ``out_dir``'s newest checkpoint)."""
    from farm_core.datasets.store import open_dataset
    from farm_core.datasets.training import split_windows
    from farm_core.policy.config import policy_config_from_features, train_config_for_preset
    from farm_core.policy.train import Trainer

    pcfg = policy_config_from_features(variant, open_dataset(dataset).features, preset)
    overrides: dict[str, Any] = {"steps": steps, "batch_size": batch_size}
    if steps is not None:
        overrides["save_every"] = max(1, steps)
        overrides["log_every"] = max(1, min(steps, 10))
        overrides["warmup_steps"] = min(train_config_for_preset(preset).warmup_steps, max(0, steps // 2))
    tcfg = train_config_for_preset(preset, **overrides)
    ds, val = split_windows(dataset, pcfg.n_obs_steps, pcfg.horizon, tcfg.val_episodes)
    trainer = Trainer(
        pcfg, tcfg, ds, out_dir, device=device, dataset_path=str(Path(dataset).resolve()), val_dataset=val
    )
    result = trainer.run(progress=False)
    return result.to_dict()


class _StageRunner:
    """Runs each named stage once: a stage with a done-marker is skipped and its recorded result returned."""

    def __init__(self, store: StageStore, say: Callable[[str], None], on_stage: StageHook | None) -> None:
        self.store = store
        self.say = say
        self.on_stage = on_stage
        self.ran: list[str] = []
        self.skipped: list[str] = []

    def __call__(self, name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        prior = self.store.done(name)
        if prior is not None:
            self.skipped.append(name)
            self.say(f"[reproduce] {name}: done before, skipped")
            if self.on_stage is not None:
                self.on_stage(name, "skipped")
            return prior
        self.say(f"[reproduce] {name}: running")
        self.store.started(name)
        s0 = time.perf_counter()
        result = fn()
        self.store.finish(name, result, time.perf_counter() - s0)
        self.ran.append(name)
        self.say(f"[reproduce] {name}: done in {time.perf_counter() - s0:.1f} s")
        if self.on_stage is not None:
            self.on_stage(name, "ran")
        return result


def _record_stage(backend: ExperimentBackend, profile: ExperimentProfile, task: str, demos_dir: Path) -> dict[str, Any]:
    """Record the expert demonstrations of ``task`` (seeds by the task's place among all tasks, so that a run
    of a subset of the tasks records the same demonstrations as the whole profile)."""
    if demos_dir.exists():  # an interrupted recording: start the task's demonstrations over
        shutil.rmtree(demos_dir)
    seed = profile.seed + 10_000 * TASKS.index(task)
    summary = backend.record(task, profile.demos_per_task, demos_dir, seed, profile.demo_max_s)
    n = int(summary.get("n_episodes", 0))
    if n < 1:
        raise DataError(f"no usable expert demonstration of '{task}' was recorded: see {demos_dir}")
    return {"dir": str(demos_dir), "n_episodes": n, "n_success": summary.get("n_success")}


def _build_stage(variant: str, demos_dir: Path, ds_dir: Path, camera_zoom: float) -> dict[str, Any]:
    """Build the variant's dataset from the task's demonstrations."""
    from farm_core.datasets.build import BuildConfig, build_dataset

    r = build_dataset(variant, demos_dir, ds_dir, BuildConfig(camera_zoom=camera_zoom, overwrite=True))
    return {"dir": str(ds_dir), "n_episodes": r.n_episodes, "n_steps": r.n_steps}


def _train_stage(
    profile: ExperimentProfile, variant: str, ds_dir: Path, train_dir: Path, device: str | None
) -> dict[str, Any]:
    """Train the variant's policy on its dataset (resuming from the newest checkpoint)."""
    r = train_policy(
        ds_dir, train_dir, variant, profile.train_preset, profile.train_steps, profile.train_batch_size, device
    )
    return {"dir": str(train_dir), "checkpoint": r["checkpoint"], "step": r["step"], "last_loss": r["last_loss"]}


def _eval_stage(
    backend: ExperimentBackend,
    profile: ExperimentProfile,
    task: str,
    variant: str,
    train_dir: Path,
    eval_dir: Path,
) -> dict[str, Any]:
    """Evaluate the trained policy on its task (an unfinished evaluation starts over)."""
    if eval_dir.exists():
        shutil.rmtree(eval_dir)
    r = backend.evaluate(
        train_dir,
        task,
        profile.rollouts,
        profile.eval_seed,
        eval_dir,
        profile.rollout_max_s,
        mode=profile.eval_mode,
        latency_s=profile.eval_latency_s,
    )
    keep = ("success_rate", "ci95", "w1_n", "w1_reason", "n", "failures", "outcomes")
    return {"task": task, "variant": variant, "dir": str(eval_dir), **{k: r.get(k) for k in keep}}


def _result_row(task: str, variant: str, ev: dict[str, Any]) -> dict[str, Any]:
    """One row of ``results.json``: our numbers next to the paper's."""
    return {
        "task": task,
        "variant": variant,
        "success_rate": ev.get("success_rate"),
        "ci95": ev.get("ci95"),
        "w1_n": ev.get("w1_n"),
        "n": ev.get("n"),
        "paper_success_rate": PAPER_SUCCESS_PCT.get(task, {}).get(variant, math.nan) / 100.0,
        "paper_w1_n": PAPER_W1_SCREW_N.get(variant) if task == "screw" else None,
    }


def _write_products(
    root: Path, profile: ExperimentProfile, results: list[dict[str, Any]]
) -> tuple[list[Path], Path, Path]:
    """The plots, ``results.json`` and ``report.md``; returns their paths."""
    plots = write_experiment_plots(root, profile, results)
    results_path = root / "results.json"
    report = root / "report.md"
    doc = {
        "profile": profile.to_dict(),
        "results": results,
        "paper": {"success_pct": PAPER_SUCCESS_PCT, "w1_screw_n": PAPER_W1_SCREW_N},
        "plots": [str(p.relative_to(root)) for p in plots],
    }
    write_json(results_path, doc)
    report.write_text(markdown_report(profile, results, [p.relative_to(root) for p in plots]))
    return plots, results_path, report


def run_experiment(
    profile: ExperimentProfile,
    out: str | Path,
    backend: ExperimentBackend,
    *,
    device: str | None = None,
    progress: Callable[[str], None] | None = None,
    on_stage: StageHook | None = None,
) -> ExperimentResult:
    """Run (or continue) the experiment of ``profile`` in ``out`` (see the module docstring).

    ``on_stage(name, status)`` is called after each stage with ``"ran"`` or ``"skipped"``; an exception
    from it (or a KeyboardInterrupt anywhere) leaves the finished stages marked, so the next call
    continues from there.
    """
    preload_policy_stack()
    t0 = time.perf_counter()
    root = Path(out)
    store = StageStore(root, profile)
    store.open()
    stage = _StageRunner(store, progress or (lambda m: log.info("%s", m)), on_stage)
    results: list[dict[str, Any]] = []
    for task in profile.tasks:
        demos_dir = root / "demos" / task
        stage(f"record/{task}", partial(_record_stage, backend, profile, task, demos_dir))
        for variant in profile.variants:
            ds_dir = root / "datasets" / task / variant
            train_dir = root / "train" / task / variant
            eval_dir = root / "eval" / task / variant
            zoom = profile.camera_zoom.get(task, 1.0)
            stage(f"build/{task}/{variant}", partial(_build_stage, variant, demos_dir, ds_dir, zoom))
            stage(f"train/{task}/{variant}", partial(_train_stage, profile, variant, ds_dir, train_dir, device))
            ev = stage(
                f"eval/{task}/{variant}", partial(_eval_stage, backend, profile, task, variant, train_dir, eval_dir)
            )
            results.append(_result_row(task, variant, ev))
    plots, results_path, report = _write_products(root, profile, results)
    return ExperimentResult(
        profile=profile.name,
        out=root,
        results=results,
        ran=stage.ran,
        skipped=stage.skipped,
        seconds=time.perf_counter() - t0,
        report=report,
        results_path=results_path,
        plots=plots,
    )


def reset_experiment(out: str | Path) -> None:
    """Discard an experiment folder's markers and products (``--restart``); other files are left alone.

    Only in a folder that is an experiment's (its ``manifest.json`` says :data:`EXPERIMENT_FORMAT`, or its
    ``stages/`` markers are there when the manifest is damaged): anywhere else ``datasets/``, ``train/``
    and the like may be someone's work, and :class:`ConfigurationError` leaves them alone."""
    root = Path(out)
    present = [n for n in EXPERIMENT_PRODUCTS if (root / n).exists()]
    if present:
        try:
            fmt = json.loads((root / "manifest.json").read_text()).get("format")
        except (OSError, ValueError, AttributeError):
            fmt = None
        if fmt != EXPERIMENT_FORMAT and not (root / "stages").is_dir():
            raise ConfigurationError(
                f"--restart: {root} is not a `farm reproduce` folder (no {EXPERIMENT_FORMAT} manifest.json), so "
                f"its {', '.join(present)} are left alone; give the --out of an experiment"
            )
    for name in EXPERIMENT_PRODUCTS:
        shutil.rmtree(root / name, ignore_errors=True)
    for name in ("manifest.json", "results.json", "report.md"):
        (root / name).unlink(missing_ok=True)


__all__ = [
    "PROFILES",
    "ExperimentBackend",
    "ExperimentProfile",
    "ExperimentResult",
    "StageStore",
    "get_profile",
    "reset_experiment",
    "run_experiment",
    "train_policy",
]
