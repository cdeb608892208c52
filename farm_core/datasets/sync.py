"""Synchronisation of a raw episode to the tactile clock (as in the paper: GelSight frames are the reference).

For every tactile frame time ``t`` (the reference steps):

- wrist camera: the nearest frame, accepted when ``|t_cam - t| <= image_tolerance_s``;
- force: the FEATS grid of that same tactile frame (``/tactile/force``; or the simulator's ground truth
  ``/tactile/force_gt`` with ``force_source = "gt"``; ``"auto"`` prefers FEATS), total normal force = grid
  sum (N, negative when pressing);
- pose: position linearly interpolated, rotation spherically (slerp) between the two bracketing tracked
  samples, accepted when they are at most ``interp_max_gap_s`` apart (or one lies within
  ``image_tolerance_s`` of t at the ends); optional ``T_base_tracker`` maps the tracker frame to the
  robot base; rotation is kept as a matrix and as 6D (first two columns, :data:`schema.POSE_NAMES`);
- width: linearly interpolated from ArUco widths (detections only) or the gripper's motor-derived width
  (``width_source``; ``"auto"`` uses ArUco when at least ``min_aruco_fraction`` of frames saw the markers).

Steps where a stream is unavailable are dropped (at most ``max_invalid_fraction`` of them, else the episode
fails). Then the idle start is trimmed (keeping ``start_margin_s`` before the first motion beyond
``idle_motion_m`` or the first contact), and the end is cut ``end_margin_s`` after the last contact
(``|F_z| > contact_threshold_n``); finally every ``subsample``-th step is kept.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation, Slerp

from farm_core.control.rotation import rot6d_from_matrix
from farm_core.errors import ConfigurationError, DataError
from farm_core.recording import channels as ch
from farm_core.recording.reader import EpisodeData, StreamData

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class SyncConfig:
    """Every synchronisation parameter; :meth:`to_dict` is stored in the dataset attrs (``sync``)."""

    image_tolerance_s: float = 0.02
    interp_max_gap_s: float = 0.1
    force_source: Literal["auto", "feats", "gt"] = "auto"
    width_source: Literal["auto", "aruco", "gripper"] = "auto"
    min_aruco_fraction: float = 0.8
    trim_idle: bool = True
    idle_motion_m: float = 0.005
    contact_threshold_n: float = 0.5
    start_margin_s: float = 0.5
    end_margin_s: float = 1.0
    subsample: int = 1
    max_invalid_fraction: float = 0.1
    T_base_tracker: tuple[float, ...] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.subsample < 1:
            raise ConfigurationError("SyncConfig.subsample must be >= 1")
        if self.image_tolerance_s <= 0 or self.interp_max_gap_s <= 0:
            raise ConfigurationError("SyncConfig tolerances must be > 0")
        if self.T_base_tracker is not None and len(self.T_base_tracker) != 16:
            raise ConfigurationError("SyncConfig.T_base_tracker must be 16 numbers (a row-major 4x4 pose)")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["T_base_tracker"] = list(self.T_base_tracker) if self.T_base_tracker is not None else None
        d["reference"] = ch.TOPIC_TACTILE
        return d


@dataclass
class SyncedEpisode:
    """One episode on the tactile clock (T steps). Indices point into the raw streams."""

    t_ns: IntArray
    tactile_index: IntArray
    camera_index: IntArray | None
    position_m: FloatArray
    rotation: FloatArray  # (T, 3, 3)
    rot6d: FloatArray  # (T, 6)
    width_m: FloatArray
    force_grid_n: npt.NDArray[np.float32] | None  # (T, 3, 24, 32)
    force_z_n: FloatArray | None
    sources: dict[str, str]
    report: dict[str, Any]

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def pose9(self) -> FloatArray:
        return np.concatenate([self.position_m, self.rot6d], axis=1)


def nearest_indices(ref_t: IntArray, t: IntArray, tolerance_ns: int) -> tuple[IntArray, npt.NDArray[np.bool_]]:
    """Index of the nearest sample in sorted ``t`` for each ``ref_t``, and whether it is within tolerance."""
    if t.size == 0:
        return np.zeros(ref_t.shape, np.int64), np.zeros(ref_t.shape, bool)
    hi = np.clip(np.searchsorted(t, ref_t), 0, t.size - 1)
    lo = np.clip(hi - 1, 0, t.size - 1)
    pick = np.where(np.abs(t[lo] - ref_t) <= np.abs(t[hi] - ref_t), lo, hi)
    ok = np.abs(t[pick] - ref_t) <= tolerance_ns
    return pick.astype(np.int64), ok


def _bracket_ok(ref_t: IntArray, t: IntArray, max_gap_ns: int, edge_tol_ns: int) -> npt.NDArray[np.bool_]:
    """True where ``ref_t`` lies between two samples at most ``max_gap_ns`` apart (or near an end sample)."""
    if t.size == 0:
        return np.zeros(ref_t.shape, bool)
    hi = np.searchsorted(t, ref_t, side="left")  # t[hi - 1] < ref <= t[hi]
    inside = (hi > 0) & (hi < t.size)
    lo_i = np.clip(hi - 1, 0, t.size - 1)
    hi_i = np.clip(hi, 0, t.size - 1)
    ok = inside & ((t[hi_i] - t[lo_i]) <= max_gap_ns)
    near_first = np.abs(ref_t - t[0]) <= edge_tol_ns
    near_last = np.abs(ref_t - t[-1]) <= edge_tol_ns
    return ok | near_first | near_last


def interpolate_linear(ref_t: IntArray, t: IntArray, values: FloatArray) -> FloatArray:
    """Per-column linear interpolation of ``values`` (N, D) at ``ref_t`` (clamped at the ends)."""
    x = (t - t[0]).astype(np.float64)
    xq = (ref_t - t[0]).astype(np.float64)
    v = values.reshape(values.shape[0], -1)
    out = np.stack([np.interp(xq, x, v[:, j]) for j in range(v.shape[1])], axis=1)
    return out.reshape((ref_t.shape[0], *values.shape[1:]))


def interpolate_rotation(ref_t: IntArray, t: IntArray, rotation: FloatArray) -> FloatArray:
    """Slerp of (N, 3, 3) rotations at ``ref_t`` (clamped at the ends); returns (T, 3, 3) proper rotations."""
    if t.size == 1:
        return np.repeat(rotation[:1], ref_t.shape[0], axis=0)
    x = (t - t[0]).astype(np.float64) / 1e9
    xq = np.clip((ref_t - t[0]).astype(np.float64) / 1e9, x[0], x[-1])
    slerp = Slerp(x, Rotation.from_matrix(rotation))
    return np.asarray(slerp(xq).as_matrix(), dtype=np.float64)


def _force_stream(ep: EpisodeData, cfg: SyncConfig) -> tuple[StreamData | None, str]:
    if cfg.force_source in ("auto", "feats") and ep.has(ch.TOPIC_FORCE):
        return ep.stream(ch.TOPIC_FORCE), "feats"
    if cfg.force_source == "feats":
        raise DataError(
            f"episode {ep.path} has no FEATS force stream ({ch.TOPIC_FORCE}): record with the force estimator, "
            "or set force_source='gt' (simulation ground truth)"
        )
    if ep.has(ch.TOPIC_FORCE_GT):
        return ep.stream(ch.TOPIC_FORCE_GT), "gt"
    return None, "none"


def _width_stream(ep: EpisodeData, cfg: SyncConfig) -> tuple[IntArray, FloatArray, str]:
    aruco = ep.streams.get(ch.TOPIC_WIDTH)
    if cfg.width_source in ("auto", "aruco") and aruco is not None and len(aruco):
        w = aruco.fields.get("width_m", np.full(len(aruco), np.nan))
        ok = np.isfinite(w)
        if cfg.width_source == "aruco" or ok.mean() >= cfg.min_aruco_fraction:
            if not ok.any():
                raise DataError(f"episode {ep.path}: the ArUco markers were never detected; use width_source='gripper'")
            return aruco.t_ns[ok], w[ok], "aruco"
    if cfg.width_source == "aruco":
        raise DataError(
            f"episode {ep.path} has no ArUco width stream ({ch.TOPIC_WIDTH}): record with the width meter "
            "or set width_source='gripper'"
        )
    grip = ep.streams.get(ch.TOPIC_GRIPPER)
    if grip is None or len(grip) == 0:
        raise DataError(f"episode {ep.path} has neither an ArUco width nor a gripper state stream: no grip width")
    return grip.t_ns, grip.fields["width_m"], "gripper"


class _Matches:
    """Which reference steps every stream could be matched at: ``valid`` (all of them) and, per stream, how
    many steps it could not be matched at (the report's ``unmatched``)."""

    def __init__(self, n: int) -> None:
        self.valid = np.ones(n, bool)
        self.unmatched: dict[str, int] = {}

    def add(self, stream: str, ok: npt.NDArray[np.bool_]) -> None:
        """Record that ``stream`` matched the steps where ``ok``; the others are no longer valid."""
        self.unmatched[stream] = int((~ok).sum())
        self.valid &= ok


def _pose_at(
    ep: EpisodeData, cfg: SyncConfig, ref: IntArray, gap_ns: int, tol_ns: int
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """Position (T, 3) and rotation (T, 3, 3) interpolated from the tracked pose samples at ``ref``, in the
    robot base when ``T_base_tracker`` is set, and where the bracketing samples allow it; raises
    :class:`DataError` when the tracker never saw the gripper."""
    pose = ep.stream(ch.TOPIC_POSE)
    tracked = np.ones(len(pose), bool)
    status = ep.streams.get(ch.TOPIC_POSE_STATUS)
    if status is not None and len(status) == len(pose) and "tracked" in status.fields:
        tracked = status.fields["tracked"].astype(bool)
    if tracked.sum() == 0:
        raise DataError(f"episode {ep.path}: the pose tracker never saw the gripper")
    pt = pose.t_ns[tracked]
    ok = _bracket_ok(ref, pt, gap_ns, tol_ns)
    position = interpolate_linear(ref, pt, pose.fields["position_m"][tracked])
    rotation = interpolate_rotation(ref, pt, pose.fields["rotation"][tracked])
    if cfg.T_base_tracker is not None:
        T = np.asarray(cfg.T_base_tracker, dtype=np.float64).reshape(4, 4)
        position = position @ T[:3, :3].T + T[:3, 3]
        rotation = np.einsum("ij,njk->nik", T[:3, :3], rotation)
    return position, rotation, ok


def _check_synchronised(ep: EpisodeData, matches: _Matches, cfg: SyncConfig) -> None:
    """Raise :class:`DataError` when the episode has no tactile steps or more than ``max_invalid_fraction``
    of them could not be matched."""
    n = matches.valid.shape[0]
    invalid_fraction = 1.0 - float(matches.valid.mean()) if n else 1.0
    if n == 0 or invalid_fraction > cfg.max_invalid_fraction:
        raise DataError(
            f"episode {ep.path}: {invalid_fraction:.0%} of the tactile steps cannot be synchronised "
            f"(unmatched per stream: {matches.unmatched}); allowed {cfg.max_invalid_fraction:.0%}. Check the "
            "streams or loosen SyncConfig tolerances"
        )


def _trim(
    cfg: SyncConfig, t_keep: IntArray, position: FloatArray, force_z: FloatArray | None
) -> tuple[int, int, npt.NDArray[np.bool_]]:
    """``(start, end, contact)`` over the kept steps (times ``t_keep``, positions ``position``): the idle start
    cut ``start_margin_s`` before the first motion or contact, the end ``end_margin_s`` after the last
    contact (nothing cut without ``trim_idle``), and where the steps are in contact."""
    start_i, end_i = 0, t_keep.size
    contact = np.abs(force_z) > cfg.contact_threshold_n if force_z is not None else np.zeros(t_keep.size, bool)
    if cfg.trim_idle and t_keep.size:
        moved = np.linalg.norm(position - position[0], axis=1) > cfg.idle_motion_m
        active = moved | contact
        if active.any():
            first = int(np.argmax(active))
            start_t = t_keep[first] - round(cfg.start_margin_s * 1e9)
            start_i = int(np.searchsorted(t_keep, start_t))
        if contact.any():
            last = int(np.flatnonzero(contact)[-1])
            end_t = t_keep[last] + round(cfg.end_margin_s * 1e9)
            end_i = int(np.searchsorted(t_keep, end_t, side="right"))
    return start_i, end_i, contact


def synchronize(ep: EpisodeData, cfg: SyncConfig | None = None, need_camera: bool = True) -> SyncedEpisode:
    """Synchronise ``ep`` to its tactile frames (see the module docstring); raises :class:`DataError` when a
    needed stream is missing or too much of the episode cannot be synchronised."""
    cfg = cfg or SyncConfig()
    ref = ep.stream(ch.TOPIC_TACTILE).t_ns
    n = ref.shape[0]
    tol_ns = round(cfg.image_tolerance_s * 1e9)
    gap_ns = round(cfg.interp_max_gap_s * 1e9)
    matches = _Matches(n)

    cam_idx: IntArray | None = None
    if need_camera:
        cam_idx, ok = nearest_indices(ref, ep.stream(ch.TOPIC_CAMERA).t_ns, tol_ns)
        matches.add("camera", ok)
    force_stream, force_src = _force_stream(ep, cfg)
    grid: npt.NDArray[np.float32] | None = None
    if force_stream is not None:
        fidx, ok = nearest_indices(ref, force_stream.t_ns, tol_ns // 4)
        matches.add("force", ok)
        grid = force_stream.fields["grid"][fidx].astype(np.float32)
    position, rotation, ok = _pose_at(ep, cfg, ref, gap_ns, tol_ns)
    matches.add("pose", ok)
    wt, wv, width_src = _width_stream(ep, cfg)
    matches.add("width", _bracket_ok(ref, wt, gap_ns, tol_ns))
    width = interpolate_linear(ref, wt, wv.reshape(-1, 1))[:, 0]
    _check_synchronised(ep, matches, cfg)

    keep = np.flatnonzero(matches.valid)
    force_z = grid[:, 2].reshape(n, -1).sum(axis=1).astype(np.float64) if grid is not None else None
    start_i, end_i, contact = _trim(cfg, ref[keep], position[keep], force_z[keep] if force_z is not None else None)
    sel = keep[start_i:end_i][:: cfg.subsample]
    if sel.size < 2:
        raise DataError(
            f"episode {ep.path}: only {sel.size} step(s) remain after synchronisation and trimming; "
            "record a longer episode or disable trim_idle"
        )
    rot = rotation[sel]
    report = {
        "raw_steps": int(n),
        "unmatched": matches.unmatched,
        "dropped_invalid": int(n - keep.size),
        "trimmed_start": int(start_i),
        "trimmed_end": int(keep.size - end_i),
        "steps": int(sel.size),
        "contact_steps": int(contact[start_i:end_i].sum()),
    }
    return SyncedEpisode(
        t_ns=ref[sel].astype(np.int64),
        tactile_index=sel.astype(np.int64),
        camera_index=cam_idx[sel] if cam_idx is not None else None,
        position_m=position[sel],
        rotation=rot,
        rot6d=rot6d_from_matrix(rot),
        width_m=width[sel],
        force_grid_n=grid[sel] if grid is not None else None,
        force_z_n=force_z[sel] if force_z is not None else None,
        sources={"force": force_src, "width": width_src},
        report=report,
    )
