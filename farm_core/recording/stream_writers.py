"""How the recorder writes each kind of sample into an episode's MCAP channels (:mod:`.channels` says what
goes on each topic). A write that fails (disk full) fails the episode instead of raising."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from farm_core.devices.samples import ArmState, CameraFrame, GripperState, PoseSample, TactileFrame
from farm_core.errors import DataError
from farm_core.recording import channels as ch
from farm_core.recording.episode import EPISODE_MCAP
from farm_core.recording.open_episode import OpenEpisode
from farm_core.recording.recorder_config import DerivedStream


def write_guarded(ep: OpenEpisode, fn: Callable[[], None]) -> None:
    """Run the write ``fn``; an error fails the episode."""
    try:
        fn()
    except Exception as err:
        ep.fail(f"writing {ep.folder / EPISODE_MCAP}: {type(err).__name__}: {err}")


def write_force_gt(ep: OpenEpisode, t_ns: int, grid_n: npt.NDArray[Any]) -> None:
    """Write the ground-truth force grid (3, 24, 32) in N of a simulated tactile frame captured at ``t_ns``."""
    write_guarded(
        ep,
        lambda: ep.grid_channel(ch.TOPIC_FORCE_GT).log(
            ch.force_grid(ep.log_time(t_ns), grid_n), log_time=ep.log_time(t_ns)
        ),
    )


def image_encoder(ep: OpenEpisode, kind: str) -> Callable[[Any], None]:
    """The worker function that JPEG-encodes a ``kind`` ("camera" or "tactile") sample onto its channel."""
    quality = ep.cfg.jpeg_quality_camera if kind == "camera" else ep.cfg.jpeg_quality_tactile
    topic = ch.TOPIC_CAMERA if kind == "camera" else ch.TOPIC_TACTILE
    frame_id = ch.FRAME_CAMERA if kind == "camera" else ch.FRAME_TACTILE
    chan = ep.image_channel(topic)

    def encode(sample: CameraFrame | TactileFrame) -> None:
        if sample.image is None:
            return
        jpeg = ch.encode_jpeg(sample.image, quality)
        lt = ep.log_time(sample.t_ns)
        chan.log(ch.compressed_image(lt, frame_id, jpeg), log_time=lt)

    return encode


def derived_writer(ep: OpenEpisode, d: DerivedStream) -> Callable[[list[Any]], None]:
    """The worker function that computes derived stream ``d`` of a batch of samples and writes the values."""

    def write(sample: Any, value: Any) -> None:
        lt = ep.log_time(sample.t_ns)
        if d.name == "force":
            if value is None:
                return
            grid = np.asarray(value, dtype=np.float32)
            ep.grid_channel(ch.TOPIC_FORCE).log(ch.force_grid(lt, grid), log_time=lt)
            tot = grid.reshape(3, -1).sum(axis=1)
            ep.json_channel(ch.TOPIC_FORCE_TOTAL).log(
                ch.json_bytes({"fx_n": float(tot[0]), "fy_n": float(tot[1]), "fz_n": float(tot[2])}), log_time=lt
            )
        else:
            width = None if value is None else float(value)
            ep.json_channel(ch.TOPIC_WIDTH).log(
                ch.json_bytes({"width_m": width if width is not None else float("nan"), "detected": width is not None}),
                log_time=lt,
            )
        ep.logs[d.name].add(int(sample.t_ns), None)

    def run(samples: list[Any]) -> None:
        if d.batch_fn is not None and len(samples) > 1:
            values = d.batch_fn(samples)
            if len(values) != len(samples):
                raise DataError(f"derived stream {d.name}: batch gave {len(values)} values for {len(samples)}")
        else:
            values = [d.fn(x) for x in samples]
        for sample, value in zip(samples, values, strict=True):
            write(sample, value)

    return run


def write_pose(ep: OpenEpisode, s: PoseSample) -> None:
    """Write a tracker pose and its tracking status."""
    lt = ep.log_time(s.t_ns)

    def w() -> None:
        ep.pose_channel(ch.TOPIC_POSE).log(
            ch.pose_in_frame(lt, ch.FRAME_TRACKER, s.position_m, s.rotation), log_time=lt
        )
        ep.json_channel(ch.TOPIC_POSE_STATUS).log(
            ch.json_bytes({"tracked": bool(s.tracked), "seq": int(s.seq)}), log_time=lt
        )

    write_guarded(ep, w)


def write_gripper(ep: OpenEpisode, s: GripperState) -> None:
    """Write a gripper state."""
    lt = ep.log_time(s.t_ns)
    payload = {
        "present_position_ticks": int(s.present_position_ticks),
        "goal_position_ticks": int(s.goal_position_ticks),
        "present_load": float(s.present_load),
        "width_m": float(s.width_m),
        "torque_enabled": bool(s.torque_enabled),
        "seq": int(s.seq),
    }
    write_guarded(ep, lambda: ep.json_channel(ch.TOPIC_GRIPPER).log(ch.json_bytes(payload), log_time=lt))


def write_arm(ep: OpenEpisode, s: ArmState) -> None:
    """Write an arm state: the end-effector pose and the wrench and error."""
    lt = ep.log_time(s.t_ns)
    T = np.asarray(s.T_base_ee, dtype=np.float64)

    def w() -> None:
        ep.pose_channel(ch.TOPIC_ARM_POSE).log(ch.pose_in_frame(lt, ch.FRAME_BASE, T[:3, 3], T[:3, :3]), log_time=lt)
        ep.json_channel(ch.TOPIC_ARM_STATE).log(
            ch.json_bytes({"wrench_ee": np.asarray(s.wrench_ee, dtype=float).tolist(), "error": s.error}),
            log_time=lt,
        )

    write_guarded(ep, w)
