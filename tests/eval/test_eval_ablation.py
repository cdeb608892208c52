"""The ablation table is generated from its record, and written only between the document's markers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from farm_core.errors import DataError
from farm_core.eval.ablation import BEGIN, END, main

DOC = {
    "timing": "one thread",
    "runs": [
        {"run": "X", "change": "base", "step_s_median": 0.25, "held_out_chunk_error": [{"step": 1000, "mean_cm": 2.5}]},
        {
            "run": "Y",
            "change": "x0",
            "step_s_median": 0.4,
            "held_out_chunk_error": [{"step": 500, "mean_cm": 0.77}],
            "image_following": {"slope": 0.374, "implied_mm": 10.8, "n_pairs": 144},
        },
    ],
    "rollouts": {"Y@1000": {"n": 10, "seed": 5000, "success_rate": 0.3, "failures": {"timeout": 7}, "latency_s": 0.12}},
    "bench": {
        "command": "farm bench policy --preset cpu --against paper",
        "machine": "M",
        "ours": {"preset": "cpu", "train_step_s_b32": 0.218, "chunk_ms": 99.9},
        "against": {"preset": "paper", "train_step_s_b32": 6.87, "chunk_ms": 964.9},
    },
}


def test_the_table_is_written_between_the_markers_from_the_record(tmp_path: Path) -> None:
    record = tmp_path / "ablation.json"
    record.write_text(json.dumps(DOC))
    doc = tmp_path / "policies.md"
    doc.write_text(f"intro\n{BEGIN}\nstale\n{END}\noutro\n")
    assert main([str(record), str(doc)]) == 0
    text = doc.read_text()
    assert text.startswith("intro\n") and text.endswith(f"{END}\noutro\n") and "stale" not in text
    assert "| X | base | 0.25 | — | 2.50 | — | — | — |" in text
    assert "| Y | x0 | 0.40 | 0.77 | — | — | — | 0.37 |" in text
    assert "| Y@1000 | 5000+ | 10 | 30 % | timeout 7 | 0.12 |" in text
    assert "`cpu` 0.22 s per training step at batch 32, 100 ms per chunk; `paper` 6.87 s" in text


def test_a_document_without_markers_is_left_alone(tmp_path: Path) -> None:
    record = tmp_path / "ablation.json"
    record.write_text(json.dumps(DOC))
    doc = tmp_path / "policies.md"
    doc.write_text("no markers here\n")
    with pytest.raises(DataError, match="marker"):
        main([str(record), str(doc)])
    assert doc.read_text() == "no markers here\n"
