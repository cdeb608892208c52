"""``farm bench sim`` runs end to end (short) and reports its numbers."""

from __future__ import annotations

import argparse

from app.bench import sim as bench_sim


def test_bench_sim_reports_the_factors() -> None:
    parser = argparse.ArgumentParser()
    bench_sim.add_arguments(parser)
    args = parser.parse_args(["--duration", "0.5", "--renders", "3"])
    result = bench_sim.run(args)
    for key in ("realtime_factor_physics", "realtime_factor_sensors", "render_ms_96", "render_ms_848x480"):
        assert result[key] > 0, key
    assert result["realtime_factor_physics"] > result["realtime_factor_sensors"]
