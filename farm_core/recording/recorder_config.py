"""What the recorder records and how: :class:`RecorderConfig`, and the derived streams (force, width) that
worker threads compute from the camera and tactile samples."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from farm_core.errors import ConfigurationError
from farm_core.recording.stats import StatsConfig

STREAM_KINDS = ("camera", "tactile", "pose", "gripper", "arm")

#: a derived stream: ``fn(sample)`` runs in a worker thread on every sample of device ``source``.
#: kind "force": fn(TactileFrame) -> (3, 24, 32) grid in N (FEATS sign), or None to skip the frame;
#: kind "width": fn(CameraFrame) -> width in m, or None when the markers are not seen.
DerivedKind = Literal["force", "width"]


@dataclass
class DerivedStream:
    """``fn(sample) -> value``; ``batch_fn(samples) -> values`` (optional) computes several queued samples in
    one call (one network forward pass), up to ``max_batch``, when the stream falls behind."""

    name: DerivedKind
    source: Literal["camera", "tactile"]
    fn: Callable[[Any], Any]
    batch_fn: Callable[[list[Any]], list[Any]] | None = None
    max_batch: int = 8
    #: what computes it (JSON-ready), kept in the episode's ``derived`` metadata so that a later
    #: re-computation can tell whether it would use the same estimator
    provenance: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder parameters (of :class:`~farm_core.recording.recorder.Recorder`).

    ``flush_interval_s``: period of MCAP flushes (the most data a crash can lose); ``chunk_size_bytes``:
    MCAP chunk target; ``queue_max``: samples an encoder may lag behind before samples are dropped (and
    counted as ``overflow``); ``read_timeout_s``: how long a source thread waits per read;
    ``first_sample_timeout_s``: how long :meth:`Recorder.start` waits for every required stream's first
    sample; ``stall_timeout_s``: a required stream silent this long fails the episode;
    ``required``: device kinds that must be present and streaming (others are recorded when present);
    ``pump_waits_for_encoders``: in pump mode a full encoder queue blocks the caller instead of dropping,
    and :meth:`Recorder.save` waits up to ``pump_drain_timeout_s`` for the queues to drain (in thread mode
    ``join_timeout_s``; what is left is counted as ``overflow``); ``derived_queue_max``: queue of a derived
    stream (small, so that a slow estimator throttles a pumped simulation instead of piling up work);
    ``source`` (thread mode): ``"tap"`` queues every published sample (lossless, see
    :class:`~farm_core.recording.sample_queues.SampleTap`), ``"read"`` uses ``Device.read`` (newest sample
    only; may miss one of two back-to-back samples).
    """

    jpeg_quality_camera: int = 90
    jpeg_quality_tactile: int = 95
    flush_interval_s: float = 0.5
    chunk_size_bytes: int = 1 << 20
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    queue_max: int = 256
    read_timeout_s: float = 0.1
    first_sample_timeout_s: float = 5.0
    stall_timeout_s: float = 2.0
    required: tuple[str, ...] = ()
    record_arm: bool = True
    record_force_gt: bool = True
    join_timeout_s: float = 2.0
    pump_waits_for_encoders: bool = True
    pump_drain_timeout_s: float = 120.0
    derived_queue_max: int = 16
    source: Literal["tap", "read"] = "tap"
    stats: StatsConfig = field(default_factory=StatsConfig)

    def __post_init__(self) -> None:
        for kind in self.required:
            if kind not in STREAM_KINDS:
                raise ConfigurationError(f"RecorderConfig.required: unknown stream '{kind}' ({STREAM_KINDS})")
        if self.flush_interval_s <= 0:
            raise ConfigurationError("RecorderConfig.flush_interval_s must be > 0")
