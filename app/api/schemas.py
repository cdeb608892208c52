"""Request and response models of the REST API (pydantic v2; rows are read with ``from_attributes``)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from sim.tasks.registry import ExpertPolicy, TaskName

VariantName = Literal["farm", "force-aware", "tactile-aware", "vision-only"]
PolicyName = Literal["checkpoint", ExpertPolicy]
OutcomeName = Literal["success", "failure"]
#: what went wrong in a failed rollout, as the operator labels it
FailureKind = Literal["crushed", "slipped", "missed", "timeout", "other"]
Name = Field(min_length=1, max_length=256)
#: a database id (positive, fits every backend's INTEGER)
DbId = Annotated[int, Field(ge=1, le=2**31 - 1)]
Notes = Field(default="", max_length=10_000)
#: the shortest rollout a run may ask for (s): a few policy steps
MIN_ROLLOUT_S = 0.1


class Orm(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Input(BaseModel):
    """Base of request bodies: strict types (no boolean for a number, no number for a boolean, no string
    for either), text stripped of surrounding whitespace before its length is checked (a name of spaces
    is empty), and no text field may hold a NUL character, which neither file paths nor PostgreSQL text
    take (it would fail deep inside with a server error instead of a clear 422)."""

    model_config = ConfigDict(strict=True, str_strip_whitespace=True)

    @field_validator("*", mode="after")
    @classmethod
    def _no_nul(cls, value: Any) -> Any:
        if isinstance(value, str) and "\x00" in value:
            raise ValueError("text must not contain NUL characters (\\x00)")
        return value


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    version: str
    rig_state: str
    database: str


# -- auth ---------------------------------------------------------------------------------------------
class TokenOut(BaseModel):
    token: str = Field(description="the bearer token; shown only now")
    name: str


class WhoAmI(BaseModel):
    id: int
    name: str
    kind: str


# -- rig ----------------------------------------------------------------------------------------------
class DeviceStatus(BaseModel):
    name: str
    connected: bool
    samples: int
    error: str | None = Field(default=None, description="the fault its driver reports (a bus failure, a reflex)")


class RigStatus(BaseModel):
    state: Literal["unavailable", "idle", "recording", "rollout", "estopped"]
    rig_name: str | None
    kind: Literal["sim", "hardware"] | None = Field(
        description="sim: the simulated rig; hardware: real drivers, on devices or on their emulators"
    )
    is_sim: bool
    message: str | None
    devices: dict[str, DeviceStatus]
    episode_id: int | None = Field(description="episode being recorded")
    run_id: int | None = Field(description="deployment run executing")
    rollout_index: int | None
    operator_running: bool = Field(description="the scripted expert is still demonstrating")
    operator_result: dict[str, Any] | None
    estop_at_ns: int | None
    live_stats: dict[str, Any] = Field(description="per-stream counts/rates/drops of the running recording")


class EstopIn(Input):
    reason: str = Field(default="emergency stop", max_length=500)


class EstopOut(BaseModel):
    state: str
    took_ms: float = Field(description="time to make the rig safe (torque off, arm stopped)")


# -- tasks and sessions -----------------------------------------------------------------------------------
class TaskOut(Orm):
    id: int
    name: str
    description: str


class SessionIn(Input):
    name: str = Name
    task: TaskName
    operator: str = Field(default="expert", min_length=1, max_length=128)
    notes: str = Notes


class SessionOut(Orm):
    id: int
    name: str
    task_id: int
    rig_id: int | None
    operator: str
    notes: str
    created_at: datetime
    closed_at: datetime | None


# -- episodes -------------------------------------------------------------------------------------------
class EpisodeStart(Input):
    session_id: DbId
    operator: str | None = Field(
        default=None, max_length=128, description="'expert' runs the scripted expert (simulation)"
    )
    seed: int | None = Field(default=None, ge=0, le=2**31 - 1)


class EpisodeOut(Orm):
    id: int
    session_id: int
    index: int
    status: Literal["recording", "saved", "discarded", "incomplete"]
    operator: str
    seed: int | None
    success: bool | None
    notes: str
    stream_stats: dict[str, Any]
    path: str | None
    duration_s: float | None
    started_at: datetime
    ended_at: datetime | None
    deleted_at: datetime | None


class EpisodeUpdate(Input):
    success: bool | None = Field(default=None, description="success label; null clears it")
    notes: str | None = Field(default=None, max_length=10_000)


class EpisodeLabel(Input):
    success: bool | None


# -- datasets -------------------------------------------------------------------------------------------
class DatasetIn(Input):
    name: str = Name
    variant: VariantName
    episode_ids: list[DbId] | None = Field(default=None, max_length=10_000)
    session_id: DbId | None = None
    only_successful: bool = Field(default=False, description="only episodes labelled successful")


class DatasetOut(Orm):
    id: int
    name: str
    variant: str
    task_id: int | None
    status: Literal["building", "ready", "failed"]
    path: str | None
    statistics: dict[str, Any]
    error: str | None
    created_at: datetime
    episode_ids: list[int] = Field(default_factory=list)
    job_id: int | None = None


# -- jobs ------------------------------------------------------------------------------------------------
class TrainingIn(Input):
    dataset_id: DbId
    variant: VariantName | None = Field(default=None, description="defaults to the dataset's variant")
    preset: Literal["smoke", "paper"] = "smoke"
    steps: int | None = Field(default=None, ge=1, le=10_000_000)


class JobOut(Orm):
    id: int
    kind: str
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    params: dict[str, Any]
    progress: float
    metrics: dict[str, Any]
    result: dict[str, Any]
    error: str | None
    exit_code: int | None
    dataset_id: int | None
    out_dir: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


class JobLog(BaseModel):
    job_id: int
    lines: list[str]


# -- checkpoints -------------------------------------------------------------------------------------------
class CheckpointOut(Orm):
    id: int
    job_id: int | None
    name: str
    variant: str | None
    path: str
    step: int | None
    metrics: dict[str, Any]
    created_at: datetime
    task: str | None = Field(default=None, description="the task it was trained for, where known")
    shipped: bool = Field(default=False, description="a policy shipped with the package (path shipped:NAME)")


class CheckpointIn(Input):
    path: str = Field(min_length=1, max_length=1024)
    name: str | None = Field(default=None, max_length=256)
    variant: VariantName | None = None


# -- deployment ------------------------------------------------------------------------------------------
class RunIn(Input):
    name: str = Name
    task: TaskName
    policy: PolicyName = "checkpoint"
    checkpoint_id: DbId | None = None
    n_rollouts: int = Field(default=20, ge=1, le=1000)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    max_duration_s: float | None = Field(
        default=None,
        ge=MIN_ROLLOUT_S,
        le=3600,
        description="cut each rollout after this much simulated time (s)",
    )


class RunOut(Orm):
    id: int
    name: str
    task: str
    policy: str
    checkpoint_id: int | None
    n_rollouts: int
    seed: int
    max_duration_s: float | None
    status: Literal["created", "running", "completed", "stopped", "failed"]
    error: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


class RolloutOut(Orm):
    id: int
    run_id: int
    index: int
    seed: int | None
    outcome_auto: str | None
    outcome_manual: str | None
    outcome: str | None = Field(description="the manual label when given, else the automatic outcome")
    failure: str | None
    notes: str
    peak_force_n: float | None
    duration_s: float | None
    force_trace: list[float] = Field(description="estimated normal force (N, negative when pressing), 25 Hz")
    w1_n: float | None
    path: str | None
    created_at: datetime


class RolloutLabel(Input):
    outcome: OutcomeName | None = Field(description="manual label; null falls back to the automatic outcome")
    notes: str | None = Field(default=None, max_length=10_000)
    failure: FailureKind | None = Field(default=None, description="what went wrong (with outcome 'failure' only)")


class OperatorStatusOut(BaseModel):
    """Where a deployment run on a hardware rig stands, for the operator."""

    run_id: int
    phase: Literal["idle", "moving_to_start", "waiting_for_scene", "rolling_out", "saving"]
    index: int | None = Field(description="the rollout in progress (0-based)")
    message: str | None
    last_rollout: dict[str, Any] | None = Field(description="how the last rollout ended: failure code, reason, episode")


class RunMetricsOut(BaseModel):
    run_id: int
    n_rollouts: int
    n_labelled: int
    n_success: int
    success_rate: float | None
    ci95: tuple[float, float] = Field(description="95 % Wilson score interval of the success rate")
    w1_n: float | None = Field(description="Wasserstein-1 (N) between demonstration and rollout forces")
    failures: dict[str, int]


class AuditOut(Orm):
    id: int
    at: datetime
    actor: str
    action: str
    target_type: str | None
    target_id: int | None
    detail: dict[str, Any]
