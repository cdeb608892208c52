"""``farm bench control --json`` end to end (short, without an inference load)."""

from __future__ import annotations

import json

import pytest

from app.cli.main import main


def test_bench_control_cli_prints_one_json_object(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["bench", "control", "--json", "--load", "none", "--duration", "1.5", "--baseline-duration", "0"])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    result = json.loads(lines[-1])
    for key in ("p50_ms", "p99_ms", "max_ms", "ticks_waiting_on_inference", "load", "device"):
        assert key in result
    assert result["load"] == "none"
    assert result["control_ticks"] >= 10  # ~37 frames in 1.5 s at 25 Hz; loose for shared CPUs
    assert 0.0 <= result["p50_ms"] <= result["p99_ms"] <= result["max_ms"]
    assert result["ticks_waiting_on_inference"] == 0
    assert result["control_period_p50_ms"] == pytest.approx(40.0, abs=10.0)
