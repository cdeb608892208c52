"""An experiment's results in the repository: ``results/<profile>/``, written as each policy's evaluation lands.

``farm reproduce --results DIR`` keeps the experiment's bulky products (demonstrations, datasets,
checkpoints, rollout traces) in its ``--out`` folder and publishes what a reader needs into ``DIR``::

    DIR/policies/<task>-<variant>.json   one policy: its evaluation (success, Wilson interval, failure kinds,
                                         W1, outcomes, rollout forces), its training summary, the latency
    DIR/demos/<task>.json                the demonstrations' normal-force trajectories (for W1 and ECDFs)
    DIR/results.json                     every number: per task and variant, beside the paper's
    DIR/plots/success_rates.png          our success rates with their 95 % intervals beside the paper's
    DIR/plots/<task>_force_ecdf.png      force ECDFs of the demonstrations and each variant's rollouts
    DIR/command.txt                      the exact command that wrote the folder

A published policy carries the profile's fingerprint. On a machine that has only the repository, the
experiment marks published policies' stages done (:meth:`ResultsStore.mark_published`), so the command
trains and evaluates only what the folder does not hold yet. :func:`results_table` is the markdown table
the README shows between its ``results`` markers (:func:`update_readme`); nothing in it is typed by hand.
"""

from __future__ import annotations

import json
import math
import platform
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from farm_core.atomic_files import write_json_atomic, write_text_atomic
from farm_core.errors import DataError
from farm_core.eval.experiment import ExperimentProfile, StageStore
from farm_core.eval.experiment_report import PAPER_SUCCESS_PCT, PAPER_W1_SCREW_N

RESULTS_FORMAT = "farm-results/1"
#: the README lines between which :func:`update_readme` writes the table (``{name}``: the profile)
README_BEGIN = "<!-- results:sim-{name}:begin -->"
README_END = "<!-- results:sim-{name}:end -->"
#: variant labels in the table, in the paper's column order
VARIANT_LABELS = {
    "farm": "FARM",
    "force-aware": "force-aware",
    "tactile-aware": "tactile-aware",
    "vision-only": "vision-only",
}


def machine() -> dict[str, Any]:
    """What ran the experiment (numbers are only comparable on the same kind of machine)."""
    import os

    import torch

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }


class ResultsStore:
    """The ``results/<profile>/`` folder of one profile (see the module docstring)."""

    def __init__(self, root: str | Path, profile: ExperimentProfile, command: str) -> None:
        self.root = Path(root)
        self.profile = profile
        self.command = command

    def policy_path(self, task: str, variant: str) -> Path:
        return self.root / "policies" / f"{task}-{variant}.json"

    def get(self, task: str, variant: str) -> dict[str, Any] | None:
        """The published policy of this profile, or None (absent, unreadable or of another profile)."""
        try:
            doc: dict[str, Any] = json.loads(self.policy_path(task, variant).read_text())
        except (OSError, ValueError):
            return None
        return doc if doc.get("fingerprint") == self.profile.fingerprint() else None

    def mark_published(self, stages: StageStore) -> list[str]:
        """Mark the stages of every published policy done in ``stages`` (and a task's recording when all
        its variants are published), so the experiment does not redo them; returns the stages marked."""
        marked: list[str] = []
        for task in self.profile.tasks:
            docs = {v: self.get(task, v) for v in self.profile.variants}
            for variant, doc in docs.items():
                if doc is None:
                    continue
                for kind in ("build", "train", "eval"):
                    name = f"{kind}/{task}/{variant}"
                    if stages.done(name) is None:
                        stages.finish(name, {"published": str(self.policy_path(task, variant)), **doc["eval"]}, 0.0)
                        marked.append(name)
            if all(d is not None for d in docs.values()) and stages.done(f"record/{task}") is None:
                stages.finish(f"record/{task}", {"published": str(self.root)}, 0.0)
                marked.append(f"record/{task}")
        return marked

    def publish_policy(
        self,
        task: str,
        variant: str,
        evaluation: Mapping[str, Any],
        training: Mapping[str, Any] | None,
        rollout_forces: Sequence[Sequence[float]],
    ) -> Path:
        """Write one policy's file (atomic); ``evaluation`` is ``farm eval``'s result dict."""
        keep = ("n", "seed", "success_rate", "ci95", "w1_n", "w1_reason", "failures", "outcomes", "mode")
        doc = {
            "format": RESULTS_FORMAT,
            "fingerprint": self.profile.fingerprint(),
            "task": task,
            "variant": variant,
            "eval": {k: evaluation.get(k) for k in keep},
            "latency_s": evaluation.get("latency_s"),
            "rollout_force": evaluation.get("rollout_force"),
            "training": dict(training or {}),
            "rollout_forces_n": [[round(float(f), 4) for f in t] for t in rollout_forces],
            "machine": machine(),
        }
        path = self.policy_path(task, variant)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, doc, indent=1, allow_nan=True)
        return path

    def publish_demos(self, task: str, forces: Sequence[Sequence[float]]) -> Path:
        path = self.root / "demos" / f"{task}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"task": task, "forces_n": [[round(float(f), 4) for f in t] for t in forces]}
        write_json_atomic(path, doc, indent=1)
        return path

    def demo_forces(self, task: str) -> list[list[float]]:
        try:
            return [list(t) for t in json.loads((self.root / "demos" / f"{task}.json").read_text())["forces_n"]]
        except (OSError, ValueError, KeyError):
            return []

    def rows(self) -> list[dict[str, Any]]:
        """One row per task and variant of the profile, published or not (``success_rate`` None)."""
        out: list[dict[str, Any]] = []
        for task in self.profile.tasks:
            for variant in self.profile.variants:
                doc = self.get(task, variant)
                ev = doc["eval"] if doc is not None else {}
                out.append(
                    {
                        "task": task,
                        "variant": variant,
                        "success_rate": ev.get("success_rate"),
                        "ci95": ev.get("ci95"),
                        "n": ev.get("n"),
                        "failures": ev.get("failures"),
                        "w1_n": ev.get("w1_n") if task == "screw" else None,
                        "latency_s": doc.get("latency_s") if doc is not None else None,
                        "training": doc.get("training") if doc is not None else None,
                        "paper_success_rate": PAPER_SUCCESS_PCT.get(task, {}).get(variant, math.nan) / 100.0,
                        "paper_w1_n": PAPER_W1_SCREW_N.get(variant) if task == "screw" else None,
                    }
                )
        return out

    def write_summary(self, readme: Path | None = None) -> Path:
        """``results.json``, the plots and ``command.txt`` from the published policies (and the README's
        table when ``readme`` is given); returns the ``results.json`` path."""
        rows = self.rows()
        plots = write_results_plots(self, rows)
        doc = {
            "format": RESULTS_FORMAT,
            "profile": self.profile.to_dict(),
            "fingerprint": self.profile.fingerprint(),
            "command": self.command,
            "machine": machine(),
            "results": rows,
            "paper": {"success_pct": PAPER_SUCCESS_PCT, "w1_screw_n": PAPER_W1_SCREW_N},
            "plots": [p.relative_to(self.root).as_posix() for p in plots],
        }
        path = self.root / "results.json"
        self.root.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, doc, indent=1, allow_nan=True)
        write_text_atomic(self.root / "command.txt", self.command + "\n")
        if readme is not None:
            update_readme(readme, self.profile.name, results_table(self.profile, rows, self.root, readme.parent))
        return path


def _pct(x: Any) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100.0 * float(x):.0f}"


def _cell(row: Mapping[str, Any]) -> str:
    paper = _pct(row.get("paper_success_rate"))
    if row.get("success_rate") is None:
        return f"— ({paper})"
    lo, hi = row.get("ci95") or (None, None)
    return f"**{_pct(row['success_rate'])}** [{_pct(lo)}–{_pct(hi)}] ({paper})"


def results_table(profile: ExperimentProfile, rows: Sequence[Mapping[str, Any]], root: Path, base: Path) -> str:
    """The README's markdown: success % [95 % Wilson interval] (the paper's) per task and variant, W1 on
    screw, how many rollouts, and links to the plots (paths relative to ``base``)."""
    by = {(r["task"], r["variant"]): r for r in rows}
    variants = list(profile.variants)
    lines = [
        "| task | " + " | ".join(VARIANT_LABELS.get(v, v) for v in variants) + " |",
        "|---|" + "---|" * len(variants),
    ]
    for task in profile.tasks:
        lines.append(f"| {task} | " + " | ".join(_cell(by[(task, v)]) for v in variants) + " |")
    if "screw" in profile.tasks:
        cells = []
        for v in variants:
            r = by[("screw", v)]
            ours = "—" if r.get("w1_n") is None else f"**{float(r['w1_n']):.2f}**"
            paper = r.get("paper_w1_n")
            cells.append(f"{ours} ({'—' if paper is None else f'{float(paper):.2f}'})")
        lines.append("| W1 on screw (N) | " + " | ".join(cells) + " |")
    done = [r for r in rows if r.get("success_rate") is not None]
    rel = root.resolve().relative_to(base.resolve()) if root.resolve().is_relative_to(base.resolve()) else root
    lines += [
        "",
        f"Success rate in % over {profile.rollouts} rollouts per policy on evaluation seeds from "
        f"{profile.eval_seed} **[95 % Wilson interval]** (the paper's); {len(done)} of {len(rows)} policies "
        f"evaluated so far. Profile `{profile.name}`: {profile.demos_per_task} expert demonstrations per task, "
        f"policy preset `{profile.train_preset}`, rollouts on the {profile.eval_mode} path. Numbers, failure kinds "
        f"and the machine: [`{rel.as_posix()}/results.json`]({rel.as_posix()}/results.json); plots: "
        f"[success rates]({rel.as_posix()}/plots/success_rates.png)"
        + (
            f", [screw force ECDFs]({rel.as_posix()}/plots/screw_force_ecdf.png)."
            if (root / "plots" / "screw_force_ecdf.png").is_file()
            else "."
        ),
    ]
    return "\n".join(lines)


def replace_between(path: Path, begin: str, end: str, text: str) -> None:
    """Replace what stands between the marker lines ``begin`` and ``end`` in ``path`` with ``text``."""
    doc = path.read_text()
    if begin not in doc or end not in doc or doc.index(begin) > doc.index(end):
        raise DataError(f"{path} lacks the marker lines {begin} ... {end}: add them where the table belongs")
    head, rest = doc.split(begin, 1)
    _, tail = rest.split(end, 1)
    write_text_atomic(path, f"{head}{begin}\n{text}\n{end}{tail}")


def update_readme(readme: Path, profile_name: str, table: str) -> None:
    """Replace what stands between the profile's two marker lines in ``readme`` with ``table``."""
    replace_between(readme, README_BEGIN.format(name=profile_name), README_END.format(name=profile_name), table)


def write_results_plots(store: ResultsStore, rows: Sequence[Mapping[str, Any]]) -> list[Path]:
    """``plots/success_rates.png`` and per task with published rollouts ``plots/<task>_force_ecdf.png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from farm_core.eval.plots import plot_force_ecdf

    profile = store.profile
    out = store.root / "plots"
    out.mkdir(parents=True, exist_ok=True)
    by = {(r["task"], r["variant"]): r for r in rows}
    fig = Figure(figsize=(3.4 * len(profile.tasks), 3.6))
    FigureCanvasAgg(fig)
    for i, task in enumerate(profile.tasks):
        ax = fig.add_subplot(1, len(profile.tasks), i + 1)
        for j, v in enumerate(profile.variants):
            r = by[(task, v)]
            if r.get("success_rate") is not None:
                lo, hi = r["ci95"]
                sr = 100.0 * float(r["success_rate"])
                ax.bar(j - 0.2, sr, 0.4, color="tab:blue", label="ours" if j == 0 else None)
                ax.errorbar(j - 0.2, sr, yerr=[[sr - 100 * lo], [100 * hi - sr]], color="k", capsize=3, lw=1)
            ax.bar(
                j + 0.2,
                100.0 * float(r["paper_success_rate"]),
                0.4,
                color="tab:orange",
                alpha=0.6,
                label="paper" if j == 0 else None,
            )
        ax.set_xticks(range(len(profile.variants)), list(profile.variants), rotation=30, ha="right", fontsize=7)
        ax.set_ylim(0, 105)
        ax.set_title(task)
        if i == 0:
            ax.set_ylabel("success rate (%)")
            ax.legend(fontsize=7)
    paths = [out / "success_rates.png"]
    fig.savefig(paths[0], dpi=110, bbox_inches="tight")
    for task in profile.tasks:
        groups: dict[str, list[list[float]]] = {}
        demos = store.demo_forces(task)
        if demos:
            groups["demonstrations"] = demos
        w1: dict[str, float] = {}
        for v in profile.variants:
            doc = store.get(task, v)
            traces = [t for t in (doc or {}).get("rollout_forces_n", []) if t]
            if traces:
                groups[v] = traces
                if doc is not None and doc["eval"].get("w1_n") is not None:
                    w1[v] = float(doc["eval"]["w1_n"])
        if len(groups) > (1 if demos else 0):
            paths.append(plot_force_ecdf(groups, out / f"{task}_force_ecdf.png", f"{task}: normal force", w1))
    return paths


def _last_metrics(train_dir: Path) -> dict[str, Any]:
    """The last record of a training's ``metrics.jsonl`` that has a held-out chunk error (else the last)."""
    try:
        records = [json.loads(x) for x in (train_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]
    except (OSError, ValueError):
        return {}
    with_val = [r for r in records if "val_chunk_mean_cm" in r]
    return (with_val or records or [{}])[-1]


def publish_from_experiment(store: ResultsStore, exp_root: Path, task: str, variant: str) -> Path:
    """Publish the finished evaluation of ``task``/``variant`` from the experiment folder ``exp_root``
    (its ``evaluation.json``, rollout traces, training stage and metrics, the demonstrations' forces)."""
    from farm_core.eval.demos import demo_context
    from farm_core.eval.records import load_record

    eval_dir = exp_root / "eval" / task / variant
    try:
        evaluation = json.loads((eval_dir / "evaluation.json").read_text())
    except (OSError, ValueError) as err:
        raise DataError(f"{eval_dir} holds no finished evaluation ({err})") from err
    traces = [load_record(p).force_n for p in sorted((eval_dir / "rollouts").glob("rollout_*.json"))]
    train_dir = exp_root / "train" / task / variant
    try:
        stage = json.loads((exp_root / "stages" / f"train__{task}__{variant}.json").read_text())
    except (OSError, ValueError):
        stage = {}
    last = _last_metrics(train_dir)
    training = {
        "steps": stage.get("result", {}).get("step"),
        "seconds": stage.get("seconds"),
        "last_loss": stage.get("result", {}).get("last_loss"),
        "step_s": last.get("step_s"),
        **{k: v for k, v in last.items() if k.startswith("val_chunk_")},
    }
    if not store.demo_forces(task):
        ds = exp_root / "datasets" / task / variant
        if (ds / "dataset.zarr").is_dir():
            store.publish_demos(task, [list(map(float, f)) for f in demo_context(ds).forces])
    return store.publish_policy(task, variant, evaluation, training, traces)


#: the variant whose policy of each task ships with the project (``farm-<task>``)
SHIPPED_VARIANT = "farm"


def ship_policy(store: ResultsStore, exp_root: Path, task: str, shipped_root: Path | None = None) -> Path:
    """Ship the experiment's FARM policy of ``task`` as ``farm-<task>`` with its published record (how it
    was trained and how it did) as ``training.json``."""
    from farm_core.policy.shipped import ship_checkpoint

    doc = store.get(task, SHIPPED_VARIANT) or {}
    record = {
        "command": store.command,
        "profile": store.profile.to_dict(),
        "training": doc.get("training"),
        "evaluation": {k: v for k, v in doc.get("eval", {}).items() if k != "outcomes"},
        "latency_s": doc.get("latency_s"),
        "machine": doc.get("machine"),
    }
    train_dir = exp_root / "train" / task / SHIPPED_VARIANT
    return ship_checkpoint(train_dir, f"{SHIPPED_VARIANT}-{task}", root=shipped_root, record=record, task=task)


def publishing_hook(
    store: ResultsStore,
    exp_root: Path,
    readme: Path | None,
    say: Callable[[str], None],
    ship: bool = False,
    shipped_root: Path | None = None,
) -> Callable[[str, str], None]:
    """An ``on_stage`` hook for :func:`~farm_core.eval.experiment.run_experiment`: after each evaluation
    stage (run now or found done) that ``store`` does not hold yet, publish it and rewrite the summary;
    with ``ship``, a FARM policy also ships (:func:`ship_policy`)."""

    def on_stage(name: str, status: str) -> None:
        kind, _, rest = name.partition("/")
        if kind != "eval" or "/" not in rest:
            return
        task, variant = rest.split("/", 1)
        if store.get(task, variant) is not None:
            return
        say(f"[reproduce] publishing {task}/{variant} into {store.root}")
        publish_from_experiment(store, exp_root, task, variant)
        store.write_summary(readme)
        if ship and variant == SHIPPED_VARIANT:
            say(f"[reproduce] shipping {task}/{variant}: {ship_policy(store, exp_root, task, shipped_root)}")

    return on_stage
