"""The CPU preset's ablation table (``docs/policies.md``) from its record, ``results/cpu-preset/ablation.json``.

``python -m farm_core.eval.ablation results/cpu-preset/ablation.json docs/policies.md`` rewrites the table
between the document's ``ablation:cpu`` markers; the numbers come only from the record.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from farm_core.eval.publish import replace_between

#: the training steps whose held-out chunk error the table shows
CURVE_STEPS = (500, 1000, 2000, 4000)
BEGIN = "<!-- ablation:cpu:begin -->"
END = "<!-- ablation:cpu:end -->"


def _curve(run: Mapping[str, Any], step: int) -> str:
    point = next((p for p in run["held_out_chunk_error"] if p["step"] == step), None)
    return "—" if point is None else f"{point['mean_cm']:.2f}"


def ablation_table(doc: Mapping[str, Any]) -> str:
    """Markdown: one row per run (its change, time per step, held-out chunk error at 500/1000/2000/4000
    steps, image following of its last checkpoint where measured) and the rollouts of the candidates that
    were rolled out."""
    lines = [
        "| run | change | s / step | chunk error (cm) at 500 | at 1000 | at 2000 | at 4000 | image following |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["runs"]:
        cells = [_curve(r, s) for s in CURVE_STEPS]
        follow = r.get("image_following")
        cells.append("—" if follow is None else f"{follow['slope']:.2f}")
        lines.append(f"| {r['run']} | {r['change']} | {r['step_s_median']:.2f} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| rolled out | seeds | rollouts | success | failures | chunk latency (s) |",
        "|---|---|---|---|---|---|",
    ]
    for name, ro in doc.get("rollouts", {}).items():
        fails = ", ".join(f"{k} {v}" for k, v in sorted(ro["failures"].items())) or "—"
        lat = "—" if ro.get("latency_s") is None else f"{ro['latency_s']:.2f}"
        seeds = "—" if ro.get("seed") is None else f"{ro['seed']}+"
        lines.append(f"| {name} | {seeds} | {ro['n']} | {100 * ro['success_rate']:.0f} % | {fails} | {lat} |")
    lines += ["", f"Timing: {doc['timing']}."]
    if "bench" in doc:
        lines += ["", _bench_line(doc["bench"])]
    return "\n".join(lines)


def _bench_line(bench: Mapping[str, Any]) -> str:
    """One sentence: both presets' training step (batch 32) and chunk from one ``farm bench policy`` run."""
    ours, other = bench["ours"], bench["against"]

    def fig(r: Mapping[str, Any]) -> str:
        step, chunk = r["train_step_s_b32"], r["chunk_ms"]
        return f"`{r['preset']}` {step:.2f} s per training step at batch 32, {chunk:.0f} ms per chunk"

    return f"Both presets in one run (`{bench['command']}`, {bench['machine']}): {fig(ours)}; {fig(other)}."


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m farm_core.eval.ablation ABLATION_JSON DOC_MD", file=sys.stderr)
        return 2
    doc = json.loads(Path(args[0]).read_text())
    replace_between(Path(args[1]), BEGIN, END, ablation_table(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
