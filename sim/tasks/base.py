"""What every simulated FARM task provides to the task environment (:mod:`sim.tasks.env`).

A :class:`SimTask` contributes its objects to the rig's MJCF as a :class:`~sim.models.umi.SceneFragment`,
randomises them on reset, applies its own physics (detachment, soil, screw resistance) before every
physics step, watches for crushing and other irreversible events after every physics step, and judges
the episode: :meth:`SimTask.check` returns a :class:`TaskOutcome` once the episode is decided.

Failure names are the fixed vocabulary of :data:`FAILURES`; the environment adds ``timeout`` and
``safety_stop`` itself.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import mujoco
import numpy as np
import numpy.typing as npt

from sim.models.umi import (
    FLANGE_SITE,
    GEL_SITE,
    GRIPPER_BODY,
    LEFT_FINGER_BODY,
    PAD_GEOM,
    RIGHT_FINGER_BODY,
    SceneFragment,
)
from sim.tasks import physics as ph

FloatArray = npt.NDArray[np.float64]

Failure = Literal["crushed", "slipped", "disengaged", "not_inserted", "tilted", "not_tight", "safety_stop", "timeout"]
FAILURES: tuple[str, ...] = (
    "crushed",
    "slipped",
    "disengaged",
    "not_inserted",
    "tilted",
    "not_tight",
    "safety_stop",
    "timeout",
)


@dataclass(frozen=True, slots=True)
class TaskOutcome:
    """How an episode ended: ``success`` or a ``failure`` from :data:`FAILURES`, and a human ``detail``."""

    success: bool
    failure: str | None
    detail: str = ""

    def __post_init__(self) -> None:
        if self.success and self.failure is not None:
            raise ValueError("a successful outcome has no failure")
        if not self.success and self.failure not in FAILURES:
            raise ValueError(f"failure must be one of {FAILURES}, got {self.failure!r}")


@dataclass
class RigParts:
    """Ids of the rig parts the tasks look at (resolved once per compiled model).

    ``pad_back_m``: distance from the TCP (fingertips) back to the gel pad centre along the approach axis (m),
    read from the compiled model; ``flange_site``: the arm flange (:data:`sim.models.umi.FLANGE_SITE`).
    """

    gripper_body: int
    gripper_geoms: frozenset[int]
    left_finger_geoms: frozenset[int]
    right_finger_geoms: frozenset[int]
    pad_geom: int
    flange_site: int
    pad_back_m: float

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> RigParts:
        g = ph.body_id(model, GRIPPER_BODY)
        left = ph.subtree_bodies(model, ph.body_id(model, LEFT_FINGER_BODY))
        right = ph.subtree_bodies(model, ph.body_id(model, RIGHT_FINGER_BODY))
        # the gel site sits at the pad centre on the left finger; the finger body's origin lies in the TCP plane
        gel = ph.site_id(model, GEL_SITE)
        finger = ph.body_id(model, LEFT_FINGER_BODY)
        pad_back = -float(model.site_pos[gel][2] + model.body_pos[finger][2])
        return cls(
            gripper_body=g,
            gripper_geoms=ph.bodies_geoms(model, ph.subtree_bodies(model, g)),
            left_finger_geoms=ph.bodies_geoms(model, left),
            right_finger_geoms=ph.bodies_geoms(model, right),
            pad_geom=ph.geom_id(model, PAD_GEOM),
            flange_site=ph.site_id(model, FLANGE_SITE),
            pad_back_m=pad_back,
        )

    def T_world_ee(self, data: mujoco.MjData) -> FloatArray:
        """Current 4x4 pose of the gripper (TCP) frame in the world."""
        T = np.eye(4)
        T[:3, :3] = data.xmat[self.gripper_body].reshape(3, 3)
        T[:3, 3] = data.xpos[self.gripper_body]
        return T

    def pad_center_w(self, data: mujoco.MjData) -> FloatArray:
        """World position of the pinch point (between the two pad centres)."""
        T = self.T_world_ee(data)
        return np.asarray(T[:3, 3] - self.pad_back_m * T[:3, 2], dtype=np.float64)

    def flange_w(self, data: mujoco.MjData) -> FloatArray:
        """World position (3,) of the arm flange, where the arm's torque limit is evaluated (m)."""
        return np.array(data.site_xpos[self.flange_site], dtype=np.float64)


@dataclass
class GraspState:
    """Per-finger normal force (N, >= 0) that the gripper exerts on an object, and contact flags."""

    left_n: float = 0.0
    right_n: float = 0.0
    any_contact: bool = False

    @property
    def squeeze_n(self) -> float:
        """The compressive force on the object: the smaller of the two finger forces."""
        return min(self.left_n, self.right_n)

    @property
    def both(self) -> bool:
        return self.left_n > 0.0 and self.right_n > 0.0


def grasp_state(model: mujoco.MjModel, data: mujoco.MjData, parts: RigParts, obj_geoms: frozenset[int]) -> GraspState:
    """Finger forces on the object made of ``obj_geoms`` (one pass over the contacts)."""
    left_n = right_n = 0.0
    any_c = False
    if data.ncon == 0:
        return GraspState()
    con = data.contact  # each data.contact / data.contact[i] access builds a view: read the ids once
    f6 = np.zeros(6)
    for i, (g1, g2) in enumerate(zip(con.geom1.tolist(), con.geom2.tolist(), strict=True)):
        if g1 in obj_geoms:
            other = g2
        elif g2 in obj_geoms:
            other = g1
        else:
            continue
        if other not in parts.gripper_geoms:
            continue
        any_c = True
        if other in parts.left_finger_geoms:
            mujoco.mj_contactForce(model, data, i, f6)
            left_n += abs(float(f6[0]))
        elif other in parts.right_finger_geoms:
            mujoco.mj_contactForce(model, data, i, f6)
            right_n += abs(float(f6[0]))
    return GraspState(left_n, right_n, any_c)


@dataclass(frozen=True)
class TaskConfig:
    """Settings every task shares.

    ``max_duration_s``: the episode is truncated (``timeout``) after this much simulated time.
    ``failure_grace_s``: after an irreversible failure is detected the episode runs this much longer (so a
    video shows it) before it terminates; 0 terminates at once.
    ``randomize``: False places every object at its nominal pose with nominal parameters.
    ``ee_torque_limit_nm``: the arm's safety limit on the external torque at the flange (N m); exceeding it
    stops the rollout with ``safety_stop``.
    """

    max_duration_s: float = 20.0
    failure_grace_s: float = 0.4
    randomize: bool = True
    ee_torque_limit_nm: float = 5.0


def jitter(rng: np.random.Generator, nominal: float, rel: float, enabled: bool = True) -> float:
    """``nominal`` scaled by a uniform factor in [1 - rel, 1 + rel] (``nominal`` when not enabled)."""
    if not enabled:
        return nominal
    return float(nominal * rng.uniform(1.0 - rel, 1.0 + rel))


def offset(rng: np.random.Generator, half_range: float, enabled: bool = True) -> float:
    """A uniform offset in [-half_range, half_range] (0 when not enabled)."""
    if not enabled:
        return 0.0
    return float(rng.uniform(-half_range, half_range))


@dataclass
class TaskState:
    """What a task remembers within an episode (subclasses add fields): its randomised ``params`` and the
    first irreversible failure (``failure`` from :data:`FAILURES`, when it happened, a human ``detail``)."""

    params: dict[str, float] = field(default_factory=dict)
    failure: str | None = None
    failure_time_s: float | None = None
    detail: str = ""

    def fail(self, failure: str, t_s: float, detail: str) -> None:
        """Record an irreversible failure at sim time ``t_s`` (s); only the first one counts."""
        if self.failure is None:
            self.failure, self.failure_time_s, self.detail = failure, t_s, detail


class SimTask(ABC):
    """One simulated FARM task (see the module docstring)."""

    name: ClassVar[str]
    config: TaskConfig
    state: TaskState

    def __init__(self) -> None:
        self.parts: RigParts | None = None

    # -- model ----------------------------------------------------------------------------------
    @abstractmethod
    def fragment(self) -> SceneFragment:
        """The task's objects as MJCF (names prefixed with the task name)."""

    def bind(self, model: mujoco.MjModel) -> None:
        """Resolve ids in a freshly compiled model."""
        self.parts = RigParts.from_model(model)
        self._bind(model)

    @abstractmethod
    def _bind(self, model: mujoco.MjModel) -> None: ...

    @property
    def rig(self) -> RigParts:
        if self.parts is None:
            raise RuntimeError(f"task '{self.name}' is not bound to a model: call bind(model) first")
        return self.parts

    # -- episode --------------------------------------------------------------------------------
    @abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Randomise objects and parameters for a new episode (the rig itself is already reset)."""

    def apply_forces(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:  # noqa: B027 (optional hook)
        """Task physics before each physics step (writes ``xfrc_applied``/``qfrc_applied`` of its own bodies)."""

    def after_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:  # noqa: B027 (optional hook)
        """Bookkeeping after each physics step (crush detection and other irreversible events)."""

    @abstractmethod
    def check(self, model: mujoco.MjModel, data: mujoco.MjData) -> TaskOutcome | None:
        """Judge the episode after an environment step: a TaskOutcome once decided, else None."""

    def recorded_failure(self) -> TaskOutcome | None:
        """An irreversible failure already detected this episode (maybe still within its grace period)."""
        st = self.state
        return None if st.failure is None else TaskOutcome(False, st.failure, st.detail)

    def failure_after_grace(self, t_s: float) -> TaskOutcome | None:
        """The recorded failure once ``config.failure_grace_s`` has passed since it happened (at sim time
        ``t_s``), else None (no failure, or still showing it)."""
        st = self.state
        if st.failure is None or st.failure_time_s is None:
            return None
        if t_s - st.failure_time_s >= self.config.failure_grace_s:
            return TaskOutcome(False, st.failure, st.detail)
        return None

    @abstractmethod
    def timeout_outcome(self, model: mujoco.MjModel, data: mujoco.MjData) -> TaskOutcome:
        """The outcome when time runs out (usually ``timeout``, or the more specific failure)."""

    @abstractmethod
    def privileged(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, Any]:
        """Simulation state a scripted expert may use for motion (object poses, parameters)."""


def ring_wall_xml(prefix: str, radius_m: float, height_m: float, n: int, overlap: float, z0_m: float, rgba: str) -> str:
    """A round wall (bowl, pot) as ``n`` boxes ``{prefix}{i}`` 3 mm thick standing on a circle of
    ``radius_m`` (inner radius; the box centres lie 3 mm further out) from ``z0_m`` up to ``z0_m + height_m``;
    each box is ``overlap`` times the chord long so the segments close the ring."""
    rc = radius_m + 0.003
    seg = 2 * rc * math.tan(math.pi / n) * overlap
    h = height_m
    walls = []
    for i in range(n):
        a = 2 * math.pi * i / n
        x, y = rc * math.cos(a), rc * math.sin(a)
        walls.append(
            f'<geom name="{prefix}{i}" type="box" size="0.003 {seg / 2:.4f} {h / 2:.4f}" '
            f'pos="{x:.4f} {y:.4f} {h / 2 + z0_m:.4f}" euler="0 0 {a:.4f}" rgba="{rgba}" group="0"/>'
        )
    return "\n".join(walls)


def scene_camera_xml(
    name: str, pos: tuple[float, float, float], look_at: tuple[float, float, float], fovy_deg: float = 45.0
) -> str:
    """An outside camera at ``pos`` looking at ``look_at`` with world z up in the image (MJCF ``<camera>``)."""
    p = np.asarray(pos, dtype=float)
    fwd = np.asarray(look_at, dtype=float) - p
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    vals = " ".join(f"{v:.5f}" for v in (*right, *up))
    return f'<camera name="{name}" pos="{p[0]:.4f} {p[1]:.4f} {p[2]:.4f}" xyaxes="{vals}" fovy="{fovy_deg}"/>'
