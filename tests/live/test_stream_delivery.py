"""Tracing received live-view images to the samples they show, and the rate of a stream on its source's grid."""

from __future__ import annotations

import numpy as np
import pytest

from app.bench.stream_delivery import Matching, Run, delivery_in_window, frame_window, match_arrivals
from app.live.streams import SentImage

MS = 1_000_000
PERIOD = 40 * MS  # the tactile sensor's 25 Hz


def _send(t_ms: float, key: int, capture_ms: float | None = None) -> SentImage:
    cap = round((t_ms if capture_ms is None else capture_ms) * MS)
    return SentImage(round(t_ms * MS), cap, cap, key)


def test_arrivals_are_matched_in_order_and_a_dropped_update_is_skipped() -> None:
    sends = [_send(0, 1), _send(40, 2), _send(80, 3), _send(120, 4)]
    # update 2 was replaced by update 3 before it went out
    m = match_arrivals(sends, [(10 * MS, 1), (95 * MS, 3), (130 * MS, 4)])
    assert m.unmatched_ns == []
    assert [d.sent.key for d in m.deliveries] == [1, 3, 4]
    assert [d.arrival_ns for d in m.deliveries] == [10 * MS, 95 * MS, 130 * MS]
    assert all(d.exact for d in m.deliveries) and [r.arrived for r in m.runs] == [1, 0, 1, 1]


def test_equal_images_all_arrived_pair_in_order() -> None:
    sends = [_send(0, 7), _send(40, 7), _send(80, 7), _send(120, 8)]
    m = match_arrivals(sends, [(70 * MS, 7), (90 * MS, 7), (130 * MS, 7), (140 * MS, 8)])
    assert [d.sent.sent_ns for d in m.deliveries] == [0, 40 * MS, 80 * MS, 120 * MS]
    assert all(d.exact for d in m.deliveries)


def test_equal_images_of_which_some_were_lost_go_to_the_oldest_sends() -> None:
    # an unchanged image sent three times; two arrive: which two is unknown, so latency is not understated
    sends = [_send(0, 7), _send(40, 7), _send(80, 7)]
    m = match_arrivals(sends, [(50 * MS, 7), (90 * MS, 7)])
    assert [d.sent.sent_ns for d in m.deliveries] == [0, 40 * MS]
    assert not any(d.exact for d in m.deliveries) and m.runs == [Run(0, 3, 2)]


def test_equal_images_sent_after_the_last_arrival_do_not_make_their_run_lossy() -> None:
    """An unchanged image (a shear channel the estimate keeps at zero) sent on after the client stopped
    listening: the sends after its last arrival are not known lost, so the window's samples of the run
    count as delivered, as those of the changing channels do."""
    sends = [_send(40.0 * k, 7) for k in range(30)]
    arrivals = [(s.sent_ns + 5 * MS, 7) for s in sends[:25]]  # the client closed at 965 ms
    m = match_arrivals(sends, arrivals)
    assert m.runs == [Run(0, 25, 25)] and all(d.exact for d in m.deliveries)
    res = delivery_in_window(m, sends, PERIOD, (0, 960 * MS), lambda t: t)
    assert res["ambiguous_runs"] == 0 and res["delivered_in_window"] == res["frames_in_window"] == 25
    # one of them lost inside the window is still a loss
    m = match_arrivals(sends, arrivals[:10] + arrivals[11:])
    res = delivery_in_window(m, sends, PERIOD, (0, 960 * MS), lambda t: t)
    assert res["ambiguous_runs"] == 1 and res["delivered_in_window"] == 24


def test_an_arrival_no_send_explains_is_counted_and_takes_nothing() -> None:
    sends = [_send(0, 1), _send(40, 2)]
    # key 9 was never recorded; key 2 "arriving" before it was sent cannot be that send
    m = match_arrivals(sends, [(5 * MS, 1), (20 * MS, 2), (41 * MS, 9), (50 * MS, 2)])
    assert m.unmatched_ns == [20 * MS, 41 * MS]
    assert [(d.sent.key, d.arrival_ns) for d in m.deliveries] == [(1, 5 * MS), (2, 50 * MS)]


@pytest.mark.parametrize(("start_ms", "first_ms", "frames"), [(0, 0, 26), (1, 40, 25), (39, 40, 25), (40, 40, 25)])
def test_the_window_holds_the_grid_points_of_its_span(start_ms: int, first_ms: int, frames: int) -> None:
    win = frame_window(grid_point_ns=2000 * MS, period_ns=PERIOD, start_ns=start_ms * MS, end_ns=1000 * MS)
    assert win.first_ns == first_ms * MS and win.frames == frames
    assert win.lo_ns == win.first_ns - PERIOD // 2 and win.hi_ns - win.lo_ns == frames * PERIOD
    with pytest.raises(ValueError, match="period"):
        frame_window(0, 0, 0, 1)


def _stream(
    n: int, lost: frozenset[int] = frozenset(), jitter_ms: float = 0.0, seed: int = 0
) -> tuple[list[SentImage], Matching]:
    """``n`` samples of a 25 Hz source starting at 1 s, captured a little off their grid points, each a new
    image, sent at capture and arriving 30 ms later unless its index is in ``lost``."""
    rng = np.random.default_rng(seed)
    sends = [_send(1000.0 + 40.0 * k + float(rng.uniform(0, jitter_ms)), k) for k in range(n)]
    arrivals = [(s.sent_ns + 30 * MS, s.key) for k, s in enumerate(sends) if k not in lost]
    return sends, match_arrivals(sends, arrivals)


def test_a_lossless_real_time_stream_reads_its_rate_wherever_the_window_starts() -> None:
    sends, m = _stream(400, jitter_ms=3.0)
    for offset_ms in np.linspace(0, 80, 17):
        start = round((1500 + offset_ms) * MS)
        res = delivery_in_window(m, sends, PERIOD, (start, start + 10_000 * MS), lambda t: t)
        assert res["fps"] == 25.0 and res["delivered_fraction"] == 1.0
        assert res["frames_in_window"] in (250, 251)
        assert res["p95_latency_ms"] == pytest.approx(30.0)
    # 249 grid points over 9.96 s: the rate is exactly the source's, not a rounding below it
    res = delivery_in_window(m, sends, PERIOD, (1500 * MS, 11_460 * MS), lambda t: t)
    assert res["frames_in_window"] == 249 and res["window_s"] == pytest.approx(9.96)
    assert res["fps"] == 25.0 and res["fps"] >= 25.0


def test_lost_samples_and_a_source_behind_real_time_lower_the_rate() -> None:
    sends, m = _stream(400, lost=frozenset({100, 101, 150}))
    window = (2000 * MS, 11_960 * MS)  # 250 grid points, samples 25..274
    res = delivery_in_window(m, sends, PERIOD, window, lambda t: t)
    assert res["frames_in_window"] == 250 and res["delivered_in_window"] == 247
    assert res["fps"] == pytest.approx(24.7)

    # the simulation fell 0.4 s behind at 5 s and its schedule restarted from there
    def behind(t: int) -> int:
        return t if t < 5000 * MS else t + 400 * MS

    res = delivery_in_window(m, sends, PERIOD, window, behind)
    assert res["window_s"] == pytest.approx(10.4) and res["fps"] == pytest.approx(247 / 10.4)
    # latency runs from the capture the view saw; the schedule's figure is reported beside it
    assert res["p95_latency_ms"] == pytest.approx(30.0) and res["p95_latency_from_schedule_ms"] is not None


def test_two_samples_on_one_grid_point_count_once() -> None:
    # a source restarted its cadence 2 ms after a sample (a reset): both arrive, one grid point is delivered
    sends = [_send(1000.0 + 40.0 * k, k) for k in range(10)] + [_send(1362.0, 10)]
    sends += [_send(1402.0 + 40.0 * k, 11 + k) for k in range(10)]
    m = match_arrivals(sends, [(s.sent_ns + 10 * MS, s.key) for s in sends])
    res = delivery_in_window(m, sends, PERIOD, (1000 * MS, 1760 * MS), lambda t: t)
    assert res["frames_in_window"] == 20 and res["delivered_in_window"] == 20 and res["fps"] == 25.0


def test_losses_among_equal_images_count_against_the_window() -> None:
    # one unchanged image from 0.5 s to 2.5 s (50 samples), of which 45 arrived; the window starts at 1 s,
    # so 12 of the run's samples lie before it: 45 - 12 = 33 of its 38 in the window count as delivered
    sends = [_send(500.0 + 40.0 * k, 7) for k in range(50)] + [_send(2500.0 + 40.0 * k, 100 + k) for k in range(30)]
    arrivals = [(sends[k].sent_ns + 20 * MS, 7) for k in range(50) if k % 10 != 9]
    arrivals += [(s.sent_ns + 20 * MS, s.key) for s in sends[50:]]
    m = match_arrivals(sends, arrivals)
    res = delivery_in_window(m, sends, PERIOD, (980 * MS, 3600 * MS), lambda t: t)
    assert res["frames_in_window"] == 66 and res["ambiguous_runs"] == 1
    assert res["delivered_in_window"] == 33 + 28


def test_samples_equal_to_the_shown_image_keep_the_client_current_without_being_sent() -> None:
    # only changes are sent: of 50 samples of a 25 Hz source, every fifth carried a new image, and one of
    # those was lost; the other 40 equalled the image shown (recorded by capture time, nothing sent)
    captures = [1000.0 + 40.0 * k for k in range(50)]
    sends = [_send(c, k) for k, c in enumerate(captures) if k % 5 == 0]
    m = match_arrivals(sends, [(s.sent_ns + 20 * MS, s.key) for s in sends if s.key != 25])
    unchanged = [round(c * MS) for k, c in enumerate(captures) if k % 5 != 0]
    res = delivery_in_window(m, sends, PERIOD, (1000 * MS, 2960 * MS), lambda t: t, None, unchanged)
    assert res["frames_in_window"] == 50 and res["delivered_in_window"] == 9
    assert res["current_in_window"] == 49 and res["current_fps"] == pytest.approx(24.5)
    assert res["fps"] == pytest.approx(4.5)


def test_latency_runs_from_when_the_source_made_the_sample_where_known() -> None:
    sends, m = _stream(60)
    window = (1000 * MS, 3000 * MS)
    made = {s.capture_device_ns: s.capture_device_ns - 12 * MS for s in sends[30:50]}  # made 12 ms earlier
    res = delivery_in_window(m, sends, PERIOD, window, lambda t: t, made.get)
    # 20 of the window's 50 samples were made 12 ms before the view's reading; the rest fall back to it
    assert res["p50_latency_ms"] == pytest.approx(30.0) and res["p95_latency_ms"] == pytest.approx(42.0)
