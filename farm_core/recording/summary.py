"""Short summaries of recorded episodes, as ``farm record`` and ``farm reproduce`` report them."""

from __future__ import annotations

from typing import Any

from farm_core.recording.episode import EpisodeMeta


def stream_summary(meta: EpisodeMeta) -> dict[str, Any]:
    """Per stream: sample count, rate (Hz), dropped frames and largest gap (ms)."""
    return {
        name: {
            "count": st.count,
            "rate_hz": round(st.rate_hz, 3),
            "dropped_frames": st.dropped_frames,
            "largest_gap_ms": round(st.largest_gap_ms, 3),
        }
        for name, st in meta.streams.items()
    }


def episode_summary(meta: EpisodeMeta, save_ms: float | None = None) -> dict[str, Any]:
    """The episode's id, status, duration (s), streams, task outcome notes and how long saving took (ms)."""
    out: dict[str, Any] = {
        "episode_id": meta.episode_id,
        "status": meta.status,
        "duration_s": round(meta.duration_s, 3),
        "streams": stream_summary(meta),
    }
    for key in ("success", "failure", "seed"):
        if key in meta.notes:
            out[key] = meta.notes[key]
    if save_ms is not None:
        out["save_ms"] = round(save_ms, 2)
    return out
