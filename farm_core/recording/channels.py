"""MCAP channels of a raw episode and the encoders that turn samples into Foxglove messages.

Every stream has its own channel. Topics (schema in brackets; Foxglove schemas are protobuf, the rest
are JSON with a JSON schema so that they plot in the Foxglove app):

======================== ============================== =================================================
topic                    schema                         content
======================== ============================== =================================================
/camera/wrist            foxglove.CompressedImage       wrist RGB, JPEG
/tactile/image           foxglove.CompressedImage       GelSight RGB, JPEG (the synchronisation clock)
/tactile/force           foxglove.Grid                  FEATS estimate 24x32 cells x (shear x, shear y,
                                                        normal z) float32 N per cell, normal < 0 pressing
/tactile/force_total     farm.ForceTotal (JSON)         grid sums fx_n, fy_n, fz_n
/tactile/force_gt        foxglove.Grid                  simulation ground truth grid (evaluation only)
/pose                    foxglove.PoseInFrame           tracked gripper in the tracker frame
/pose/status             farm.PoseStatus (JSON)         tracked flag
/gripper/state           farm.GripperState (JSON)       motor position/goal ticks, load, width_m, torque
/gripper/width_aruco     farm.Width (JSON)              ArUco finger-marker width_m (NaN when not seen)
/arm/pose                foxglove.PoseInFrame           end effector in the robot base
/arm/state               farm.ArmState (JSON)           wrench (N, N m), error
/targets/<name>          farm.Values (JSON)             application streams (expert or policy targets)
======================== ============================== =================================================

``log_time`` of a message is the sample's capture time mapped to wall clock (see
:class:`farm_core.recording.episode.EpisodeMeta`); the message ``timestamp`` equals it.
"""

from __future__ import annotations

import json
import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from foxglove import Schema
from foxglove.messages import (
    CompressedImage,
    Grid,
    PackedElementField,
    PackedElementFieldNumericType,
    Pose,
    PoseInFrame,
    Quaternion,
    Timestamp,
    Vector2,
    Vector3,
)
from scipy.spatial.transform import Rotation

from farm_core.errors import DataError

TOPIC_CAMERA = "/camera/wrist"
TOPIC_TACTILE = "/tactile/image"
TOPIC_FORCE = "/tactile/force"
TOPIC_FORCE_TOTAL = "/tactile/force_total"
TOPIC_FORCE_GT = "/tactile/force_gt"
TOPIC_POSE = "/pose"
TOPIC_POSE_STATUS = "/pose/status"
TOPIC_GRIPPER = "/gripper/state"
TOPIC_WIDTH = "/gripper/width_aruco"
TOPIC_ARM_POSE = "/arm/pose"
TOPIC_ARM_STATE = "/arm/state"
TARGET_PREFIX = "/targets/"

GRID_FIELDS = ("shear_x", "shear_y", "normal_z")
#: GelSight Mini FEATS cell pitch (m)
GRID_CELL_M = 0.00071

FRAME_CAMERA = "wrist_camera"
FRAME_TACTILE = "gelsight"
FRAME_TRACKER = "tracker"
FRAME_BASE = "base"


def _json_schema(name: str, properties: dict[str, Any]) -> Schema:
    body = {"title": name, "type": "object", "properties": properties}
    return Schema(name=name, encoding="jsonschema", data=json.dumps(body).encode())


_NUM = {"type": "number"}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}
_VEC = {"type": "array", "items": {"type": "number"}}

JSON_SCHEMAS: dict[str, Schema] = {
    TOPIC_FORCE_TOTAL: _json_schema("farm.ForceTotal", {"fx_n": _NUM, "fy_n": _NUM, "fz_n": _NUM}),
    TOPIC_POSE_STATUS: _json_schema("farm.PoseStatus", {"tracked": _BOOL, "seq": _INT}),
    TOPIC_GRIPPER: _json_schema(
        "farm.GripperState",
        {
            "present_position_ticks": _INT,
            "goal_position_ticks": _INT,
            "present_load": _NUM,
            "width_m": _NUM,
            "torque_enabled": _BOOL,
            "seq": _INT,
        },
    ),
    TOPIC_WIDTH: _json_schema("farm.Width", {"width_m": _NUM, "detected": _BOOL}),
    TOPIC_ARM_STATE: _json_schema("farm.ArmState", {"wrench_ee": _VEC, "error": {"type": ["string", "null"]}}),
}
VALUES_SCHEMA_NAME = "farm.Values"


def values_schema() -> Schema:
    """Schema of a ``/targets/<name>`` channel: an object of numbers, number arrays or strings."""
    return _json_schema(VALUES_SCHEMA_NAME, {})


def timestamp(log_time_ns: int) -> Timestamp:
    return Timestamp(sec=log_time_ns // 1_000_000_000, nsec=log_time_ns % 1_000_000_000)


def encode_jpeg(image_rgb: npt.NDArray[np.uint8], quality: int) -> bytes:
    """JPEG bytes of an HxWx3 uint8 RGB image."""
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise DataError(f"expected an HxWx3 uint8 RGB image, got {image_rgb.shape} {image_rgb.dtype}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise DataError("JPEG encoding failed")
    return bytes(buf.tobytes())


def decode_jpeg(data: bytes) -> npt.NDArray[np.uint8]:
    """HxWx3 uint8 RGB from JPEG (or PNG) bytes."""
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if arr is None:
        raise DataError("image bytes in the recording are not a decodable JPEG/PNG")
    return np.ascontiguousarray(cv2.cvtColor(arr, cv2.COLOR_BGR2RGB))


def compressed_image(log_time_ns: int, frame_id: str, jpeg: bytes) -> CompressedImage:
    return CompressedImage(timestamp=timestamp(log_time_ns), frame_id=frame_id, data=jpeg, format="jpeg")


def force_grid(log_time_ns: int, grid_n: npt.NDArray[Any], frame_id: str = FRAME_TACTILE) -> Grid:
    """A Foxglove Grid from a (3, rows, cols) force grid: cells interleave (shear x, shear y, normal z)."""
    g = np.asarray(grid_n, dtype=np.float32)
    if g.ndim != 3 or g.shape[0] != 3:
        raise DataError(f"force grid must be (3, rows, cols), got {g.shape}")
    cols = g.shape[2]
    cells = np.ascontiguousarray(np.transpose(g, (1, 2, 0)))  # rows x cols x 3
    return Grid(
        timestamp=timestamp(log_time_ns),
        frame_id=frame_id,
        column_count=cols,
        cell_size=Vector2(x=GRID_CELL_M, y=GRID_CELL_M),
        row_stride=cols * 12,
        cell_stride=12,
        fields=[
            PackedElementField(name=n, offset=4 * k, type=PackedElementFieldNumericType.Float32)
            for k, n in enumerate(GRID_FIELDS)
        ],
        data=cells.tobytes(),
    )


def grid_from_message(column_count: int, row_stride: int, data: bytes) -> npt.NDArray[np.float32]:
    """Inverse of :func:`force_grid`: (3, rows, cols) float32."""
    cols = int(column_count)
    if cols <= 0 or row_stride != cols * 12 or len(data) % row_stride:
        raise DataError("force grid message has an unexpected layout")
    cells = np.frombuffer(data, dtype=np.float32).reshape(-1, cols, 3)
    return np.ascontiguousarray(np.transpose(cells, (2, 0, 1)))


def pose_in_frame(
    log_time_ns: int, frame_id: str, position_m: npt.NDArray[Any], rotation: npt.NDArray[Any]
) -> PoseInFrame:
    """PoseInFrame from a position (3,) and a 3x3 rotation matrix."""
    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat()
    p = np.asarray(position_m, dtype=np.float64)
    return PoseInFrame(
        timestamp=timestamp(log_time_ns),
        frame_id=frame_id,
        pose=Pose(
            position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
        ),
    )


def json_bytes(payload: dict[str, Any]) -> bytes:
    """Compact JSON; non-finite floats become null (JSON has no NaN)."""

    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, np.generic):
            return clean(v.item())
        if isinstance(v, np.ndarray):
            return [clean(x) for x in v.tolist()]
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v

    return json.dumps({k: clean(v) for k, v in payload.items()}, separators=(",", ":")).encode()
