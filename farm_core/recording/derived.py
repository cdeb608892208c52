"""Derived streams computed while recording: FEATS force from tactile frames, ArUco width from camera frames.

Both run in the recorder's worker threads (never on the device or stepping thread). They are built from the
project's own pipelines (:mod:`farm_core.force.pipeline`, :mod:`farm_core.calibration.aruco_width`), so a
recording carries exactly what the controller and the policy see at run time.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from farm_core.devices.samples import CameraFrame, TactileFrame
from farm_core.errors import CalibrationError, ConfigurationError
from farm_core.recording.recorder_config import DerivedStream


def feats_force_stream(
    pipeline: Any | None = None, sensor: Any | None = None, device: str | None = None
) -> DerivedStream:
    """``/tactile/force`` + ``/tactile/force_total`` from every tactile frame with an image.

    ``pipeline``: a :class:`farm_core.force.pipeline.TactileForcePipeline` (default: the shipped estimator
    on ``device``, None meaning :func:`farm_core.force.estimator.feats_device`'s default, with the marker
    reference of ``sensor``, the rig's tactile sensor, when it has one).
    Raises :class:`ConfigurationError` when the force package or its weights are not available.
    """
    if pipeline is None:
        try:
            from farm_core.force.pipeline import TactileForcePipeline

            pipeline = TactileForcePipeline.for_sensor(sensor, device=device)
        except (ImportError, FileNotFoundError, OSError) as err:
            raise ConfigurationError(
                f"FEATS force estimator unavailable ({err}): train or install its weights"
            ) from err
        except Exception as err:
            raise ConfigurationError(f"FEATS force estimator unavailable ({type(err).__name__}: {err})") from err
    pipe = pipeline

    def estimate(frame: TactileFrame) -> Any:
        if frame.image is None:
            return None
        return np.asarray(pipe(frame).estimate.grid_n, dtype=np.float32)

    def estimate_batch(frames: list[TactileFrame]) -> list[Any]:
        with_image = [f for f in frames if f.image is not None]
        grids = iter(pipe.process_batch(with_image)) if with_image else iter(())
        return [
            np.asarray(next(grids).estimate.grid_n, dtype=np.float32) if f.image is not None else None for f in frames
        ]

    provenance = getattr(getattr(pipe, "estimator", None), "provenance", None)
    return DerivedStream(
        "force",
        "tactile",
        estimate,
        batch_fn=estimate_batch,
        provenance=provenance() if callable(provenance) else {"estimator": type(pipe).__name__},
    )


def aruco_width_stream(config: Any) -> DerivedStream:
    """``/gripper/width_aruco`` from every wrist frame; ``config`` is an
    :class:`farm_core.calibration.aruco_width.ArucoWidthConfig`. Frames without both markers give NaN."""
    from farm_core.calibration.aruco_width import ArucoWidthMeter

    meter = ArucoWidthMeter(config)

    def measure(frame: CameraFrame) -> float | None:
        try:
            return float(meter.measure(frame.image).width_m)
        except CalibrationError:
            return None

    provenance = {
        "method": "ArUco markers",
        "dictionary": config.dictionary,
        "marker_ids": [int(i) for i in config.marker_ids],
        "marker_size_m": float(config.marker_size_m),
        "width_offset_m": float(config.width_offset_m),
    }
    return DerivedStream("width", "camera", measure, provenance=provenance)
