"""Per-stream statistics from capture times (and device sequence numbers where they exist)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from farm_core.recording.episode import StreamStats


@dataclass(frozen=True)
class StatsConfig:
    """``missed_period_factor``: a gap longer than this many nominal periods counts as missed samples."""

    missed_period_factor: float = 1.5


def compute_stream_stats(
    topic: str,
    t_ns: npt.ArrayLike,
    seq: npt.ArrayLike | None = None,
    nominal_rate_hz: float | None = None,
    overflow: int = 0,
    config: StatsConfig | None = None,
) -> StreamStats:
    """Statistics of one stream.

    ``t_ns``: capture times (ns) in recording order. ``seq``: device sequence numbers or None; gaps in a
    strictly increasing sequence count as ``seq_gaps``. With ``nominal_rate_hz`` (else the median interval)
    every gap longer than ``missed_period_factor`` periods counts ``round(gap / period) - 1`` missed periods.
    """
    cfg = config or StatsConfig()
    t = np.asarray(t_ns, dtype=np.int64)
    st = StreamStats(topic=topic, count=int(t.size), nominal_rate_hz=nominal_rate_hz, overflow=int(overflow))
    if t.size == 0:
        st.dropped_frames = st.overflow
        return st
    st.first_t_ns = int(t[0])
    st.last_t_ns = int(t[-1])
    if t.size >= 2:
        order = np.sort(t)
        gaps = np.diff(order)
        span = float(order[-1] - order[0])
        st.rate_hz = (t.size - 1) / (span / 1e9) if span > 0 else 0.0
        st.largest_gap_ms = float(gaps.max()) / 1e6
        period_ns = 1e9 / nominal_rate_hz if nominal_rate_hz else float(np.median(gaps))
        if period_ns > 0:
            long_gaps = gaps[gaps > cfg.missed_period_factor * period_ns]
            st.missed_periods = int(np.sum(np.maximum(np.rint(long_gaps / period_ns) - 1, 0)))
    if seq is not None:
        s = np.asarray(seq, dtype=np.int64)
        if s.size >= 2:
            d = np.diff(s)
            if np.all(d > 0):
                st.seq_gaps = int(np.sum(d - 1))
    st.dropped_frames = max(st.seq_gaps, st.missed_periods) + st.overflow
    return st
