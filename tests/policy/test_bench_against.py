"""``farm bench policy --against PRESET``: a second preset timed in the same run, with ratios."""

from __future__ import annotations

import argparse

import pytest


def test_the_against_preset_is_measured_in_the_same_run_with_ratios() -> None:
    from app.bench import policy as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(
        [
            "--preset",
            "smoke",
            "--against",
            "cpu",
            "--train-batches",
            "2",
            "--chunk-repeats",
            "1",
            "--train-repeats",
            "1",
            "--threads",
            "1",
            "--modes",
            "fp32",
            "--no-cuda",
        ]
    )
    result = bench.run(args)
    other = result["against"]
    assert result["preset"] == "smoke" and other["preset"] == "cpu"
    assert other["params"] > result["params"] > 0  # the cpu preset's U-Net is wider than smoke's
    assert result["against_ratio_chunk"] == pytest.approx(result["chunk_ms"] / other["chunk_ms"])
    assert result["against_ratio_b2"] == pytest.approx(result["train_step_s_b2"] / other["train_step_s_b2"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--against", "gpu"])
