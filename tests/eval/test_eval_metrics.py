"""Wilson intervals, equal-mass Wasserstein-1, ECDF and trace plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.optimize import brentq

from farm_core.errors import ConfigurationError, DataError
from farm_core.eval.metrics import equal_mass_samples, success_rate, w1_equal_mass, weighted_ecdf, wilson_interval
from farm_core.eval.plots import plot_force_ecdf, plot_force_trace
from farm_core.eval.records import RolloutRecord, load_record, save_record


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [
        (0, 20, 0.0, 0.1611),  # 3.8415 / (20 + 3.8415)
        (10, 20, 0.2993, 0.7007),
        (20, 20, 0.8389, 1.0),
        (19, 20, 0.7639, 0.9911),
        (1, 10, 0.0179, 0.4042),
    ],
)
def test_wilson_matches_published_values(k: int, n: int, low: float, high: float) -> None:
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-4)
    assert hi == pytest.approx(high, abs=1e-4)


@pytest.mark.parametrize(("k", "n"), [(3, 20), (13, 20), (7, 50), (1, 3)])
def test_wilson_is_the_score_test_inversion(k: int, n: int) -> None:
    """Independent check: the bounds are the p where |p_hat - p| = z sqrt(p (1 - p) / n)."""
    z = 1.959963984540054
    p_hat = k / n

    def score(p: float) -> float:
        return (p_hat - p) ** 2 - z * z * p * (1 - p) / n

    lo = brentq(score, 1e-12, p_hat)
    hi = brentq(score, p_hat, 1 - 1e-12)
    got = wilson_interval(k, n)
    assert got[0] == pytest.approx(lo, abs=1e-9)
    assert got[1] == pytest.approx(hi, abs=1e-9)


def test_success_rate_and_bad_input() -> None:
    rate, ci = success_rate([True] * 19 + [False])
    assert rate == 0.95 and ci[0] < 0.95 < ci[1]
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ConfigurationError):
        wilson_interval(5, 3)


def test_success_rate_edge_cases() -> None:
    """n = 0: no rate and the uninformative interval; no / all successes: exact 0 / 1 bounds."""
    assert success_rate([]) == (None, (0.0, 1.0))
    for n in (1, 3, 20, 1000):
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(0, n)[1] < 1.0
        assert wilson_interval(n, n)[1] == 1.0 and wilson_interval(n, n)[0] > 0.0
    rate, ci = success_rate([True, True])
    assert rate == 1.0 and ci[1] == 1.0
    with pytest.raises(ConfigurationError):
        wilson_interval(-1, 3)
    with pytest.raises(ConfigurationError):
        wilson_interval(1, 3, confidence=1.0)


def test_w1_edge_cases() -> None:
    """No force samples on a side: no W1 (None); empty trajectories carry no mass; NaN is refused."""
    assert w1_equal_mass([], [[1.0]]) is None
    assert w1_equal_mass([[1.0]], []) is None
    assert w1_equal_mass([[], []], [[1.0]]) is None
    assert w1_equal_mass([[1.0]], [[], []]) is None
    assert w1_equal_mass([[0.0], []], [[], [2.0]]) == pytest.approx(2.0)
    with pytest.raises(DataError):
        w1_equal_mass([[0.0, np.inf]], [[1.0]])
    with pytest.raises(DataError):
        w1_equal_mass([[0.0]], [[np.nan]])


def test_w1_unequal_sample_sizes() -> None:
    # demos: one long trace at 0 N, one short trace at -2 N -> half the mass at each value
    demos = [[0.0, 0.0, 0.0], [-2.0]]
    assert w1_equal_mass(demos, [[0.0]]) == pytest.approx(1.0)  # pooled uniform weights would give 0.5
    assert w1_equal_mass(demos, [[-1.0]]) == pytest.approx(1.0)
    assert w1_equal_mass(demos, demos) == pytest.approx(0.0)
    # 1 demo against 3 rollouts of lengths 1, 2 and 5: masses 1/3 at each trajectory's level
    rollouts = [[1.0], [2.0, 2.0], [3.0] * 5]
    assert w1_equal_mass([[2.0] * 7], rollouts) == pytest.approx((1.0 + 0.0 + 1.0) / 3)
    assert w1_equal_mass(rollouts, [[2.0] * 7]) == pytest.approx((1.0 + 0.0 + 1.0) / 3)  # symmetric


def test_equal_mass_weights() -> None:
    values, weights = equal_mass_samples([[1.0, 2.0, 3.0, 4.0], [10.0]])
    np.testing.assert_allclose(values, [1, 2, 3, 4, 10])
    np.testing.assert_allclose(weights, [1 / 8, 1 / 8, 1 / 8, 1 / 8, 1 / 2])
    assert weights.sum() == pytest.approx(1.0)
    with pytest.raises(DataError):
        equal_mass_samples([[], []])
    with pytest.raises(DataError):
        equal_mass_samples([[np.nan]])


def test_w1_equal_mass_hand_computed() -> None:
    # demos: A = (0, 0, 0) and B = (4): masses 1/2 at 0 and 1/2 at 4
    # rollouts: C = (1) and D = (1, 3): masses 1/2 + 1/4 = 3/4 at 1 and 1/4 at 3
    # W1 = integral |F_u - F_v| = |0.5 - 0| * 1 + |0.5 - 0.75| * 2 + |0.5 - 1| * 1 = 1.5
    demos = [np.zeros(3), np.array([4.0])]
    rollouts = [np.array([1.0]), np.array([1.0, 3.0])]
    assert w1_equal_mass(demos, rollouts) == pytest.approx(1.5)
    # pooling the samples instead would weight A three times as much as B (a different number)
    from scipy.stats import wasserstein_distance

    assert wasserstein_distance(np.concatenate(demos), np.concatenate(rollouts)) != pytest.approx(1.5)
    # a shifted copy is exactly the shift away, whatever the trajectory lengths
    rng = np.random.default_rng(0)
    trajs = [rng.normal(-5, 1, size=n) for n in (30, 200, 75)]
    assert w1_equal_mass(trajs, [t - 0.7 for t in trajs]) == pytest.approx(0.7)
    assert w1_equal_mass(trajs, trajs) == pytest.approx(0.0, abs=1e-12)


def test_weighted_ecdf() -> None:
    x, cdf = weighted_ecdf([3.0, 1.0, 2.0], [0.5, 0.25, 0.25])
    np.testing.assert_allclose(x, [1, 2, 3])
    np.testing.assert_allclose(cdf, [0.25, 0.5, 1.0])


def _png_has_content(path: Path) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64)
    assert img.shape[0] > 100 and img.shape[1] > 100
    assert img.std() > 5.0  # not a blank canvas


def test_plots_are_written_as_png(tmp_path: Path, artifacts_dir: Path) -> None:
    rng = np.random.default_rng(2)
    demos = [rng.normal(-4, 0.5, size=n) for n in (40, 60)]
    rolls = [rng.normal(-6, 1.0, size=n) for n in (50, 20, 30)]
    for out in (tmp_path, artifacts_dir / "eval"):
        p = plot_force_ecdf({"demonstrations": demos, "farm": rolls}, out / "force_ecdf.png", w1_n={"farm": 2.0})
        _png_has_content(p)
        rec = RolloutRecord(
            0,
            7,
            False,
            "crushed",
            10,
            1.4,
            force_t_s=list(np.linspace(0, 1.4, 35)),
            force_n=list(np.linspace(0, -12, 35)),
        )
        _png_has_content(plot_force_trace(rec, out / "trace.png"))


def test_record_round_trip(tmp_path: Path) -> None:
    rec = RolloutRecord(3, 11, True, None, 42, 6.0, 0.5, -4.2, True, False, [0.0, 0.04], [-1.0, -4.2])
    jpath, cpath = save_record(rec, tmp_path)
    assert load_record(jpath) == rec
    assert cpath.read_text().splitlines() == ["t_s,force_n", "0.000000,-1.000000", "0.040000,-4.200000"]
    assert "force_n" not in rec.summary() and rec.summary()["peak_force_n"] == -4.2
    jpath.write_text("{}")
    with pytest.raises(DataError):
        load_record(jpath)
