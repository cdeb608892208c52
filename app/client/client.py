"""``FarmClient``: the whole lab flow from a script, over the REST API.

Responses are the API's own pydantic models (:mod:`app.api.schemas`); errors raise
:class:`FarmAPIError` with the HTTP status and the server's message.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, Self, TypeVar

import httpx
from pydantic import BaseModel, TypeAdapter

from app.api.schemas import (
    CheckpointOut,
    DatasetOut,
    EpisodeOut,
    EstopOut,
    Health,
    JobLog,
    JobOut,
    RigStatus,
    RolloutOut,
    RunMetricsOut,
    RunOut,
    SessionOut,
    TaskOut,
    WhoAmI,
)

M = TypeVar("M", bound=BaseModel)
API = "/api/v1"
FINISHED_JOB = ("succeeded", "failed", "cancelled")
FINISHED_RUN = ("completed", "stopped", "failed")


class FarmAPIError(Exception):
    """An error answer: ``status_code`` and the server's ``detail`` message."""

    def __init__(self, status_code: int, detail: str) -> None:
        super().__init__(f"{status_code}: {detail}")
        self.status_code = status_code
        self.detail = detail


class FarmClient:
    """A client of one FARM Lab server. ``token``: an API token (``farm token create``)."""

    def __init__(self, base_url: str, token: str | None, timeout_s: float = 30.0) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout_s)

    @classmethod
    def login(cls, base_url: str, login_token: str, timeout_s: float = 30.0) -> FarmClient:
        """Exchange the one-time token of ``farm serve``'s login URL for an API token."""
        with cls(base_url, login_token, timeout_s) as tmp:
            token = tmp._request("POST", "/auth/login")["token"]
        return cls(base_url, token, timeout_s)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # -- plumbing -----------------------------------------------------------------------------------------
    def _request(self, method: str, path: str, **kwargs: Any) -> Any:
        r = self.http.request(method, API + path, **kwargs)
        if r.status_code >= 400:
            try:
                detail = str(r.json().get("detail", r.text))
            except (ValueError, AttributeError):
                detail = r.text
            raise FarmAPIError(r.status_code, detail)
        return r.json() if r.content else None

    def _one(self, model: type[M], method: str, path: str, **kwargs: Any) -> M:
        return model.model_validate(self._request(method, path, **kwargs))

    def _many(self, model: type[M], path: str, **params: Any) -> list[M]:
        clean = {k: v for k, v in params.items() if v is not None}
        return TypeAdapter(list[model]).validate_python(self._request("GET", path, params=clean))  # type: ignore[valid-type]

    @staticmethod
    def _poll(get: Callable[[], M], done: Callable[[M], bool], timeout_s: float, what: str) -> M:
        deadline = time.monotonic() + timeout_s
        while True:
            value = get()
            if done(value):
                return value
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what} did not finish within {timeout_s} s")
            time.sleep(0.5)

    # -- health, auth, rig -------------------------------------------------------------------------------
    def health(self) -> Health:
        return self._one(Health, "GET", "/health")

    def whoami(self) -> WhoAmI:
        return self._one(WhoAmI, "GET", "/auth/me")

    def rig(self) -> RigStatus:
        return self._one(RigStatus, "GET", "/rig")

    def estop(self, reason: str = "emergency stop") -> EstopOut:
        return self._one(EstopOut, "POST", "/rig/estop", json={"reason": reason})

    def reset(self) -> RigStatus:
        return self._one(RigStatus, "POST", "/rig/reset")

    def tasks(self) -> list[TaskOut]:
        return self._many(TaskOut, "/tasks")

    # -- sessions and episodes -----------------------------------------------------------------------------
    def create_session(self, name: str, task: str, operator: str = "expert", notes: str = "") -> SessionOut:
        body = {"name": name, "task": task, "operator": operator, "notes": notes}
        return self._one(SessionOut, "POST", "/sessions", json=body)

    def sessions(self) -> list[SessionOut]:
        return self._many(SessionOut, "/sessions")

    def close_session(self, session_id: int) -> SessionOut:
        return self._one(SessionOut, "POST", f"/sessions/{session_id}/close")

    def start_episode(self, session_id: int, operator: str | None = None, seed: int | None = None) -> EpisodeOut:
        body: dict[str, Any] = {"session_id": session_id, "operator": operator, "seed": seed}
        return self._one(EpisodeOut, "POST", "/episodes", json=body)

    def wait_for_operator(self, timeout_s: float = 600.0) -> RigStatus:
        """Wait until the scripted expert finished its demonstration (then save or discard)."""
        return self._poll(self.rig, lambda s: not s.operator_running, timeout_s, "the scripted expert")

    def save_episode(self, episode_id: int) -> EpisodeOut:
        return self._one(EpisodeOut, "POST", f"/episodes/{episode_id}/save")

    def discard_episode(self, episode_id: int) -> EpisodeOut:
        return self._one(EpisodeOut, "POST", f"/episodes/{episode_id}/discard")

    def stop_episode(self, episode_id: int) -> EpisodeOut:
        return self._one(EpisodeOut, "POST", f"/episodes/{episode_id}/stop")

    def record_expert_episode(self, session_id: int, seed: int | None = None, timeout_s: float = 600.0) -> EpisodeOut:
        """Start an episode driven by the scripted expert (simulation), wait for it, save it."""
        ep = self.start_episode(session_id, operator="expert", seed=seed)
        self.wait_for_operator(timeout_s)
        return self.save_episode(ep.id)

    def episodes(
        self, session_id: int | None = None, status: str | None = None, include_deleted: bool = False
    ) -> list[EpisodeOut]:
        return self._many(
            EpisodeOut, "/episodes", session_id=session_id, status=status, include_deleted=include_deleted
        )

    def episode(self, episode_id: int) -> EpisodeOut:
        return self._one(EpisodeOut, "GET", f"/episodes/{episode_id}")

    def label_episode(self, episode_id: int, success: bool | None) -> EpisodeOut:
        return self._one(EpisodeOut, "PUT", f"/episodes/{episode_id}/label", json={"success": success})

    def set_episode_notes(self, episode_id: int, notes: str) -> EpisodeOut:
        return self._one(EpisodeOut, "PATCH", f"/episodes/{episode_id}", json={"notes": notes})

    def delete_episode(self, episode_id: int) -> EpisodeOut:
        """Move the episode to the trash (undo with :meth:`restore_episode`)."""
        return self._one(EpisodeOut, "DELETE", f"/episodes/{episode_id}")

    def restore_episode(self, episode_id: int) -> EpisodeOut:
        return self._one(EpisodeOut, "POST", f"/episodes/{episode_id}/restore")

    def download_mcap(self, episode_id: int, path: str | Path) -> Path:
        out = Path(path)
        with self.http.stream("GET", f"{API}/episodes/{episode_id}/mcap") as r:
            if r.status_code >= 400:
                r.read()
                raise FarmAPIError(r.status_code, str(r.json().get("detail", r.text)))
            with out.open("wb") as f:
                for chunk in r.iter_bytes():
                    f.write(chunk)
        return out

    # -- datasets, jobs, checkpoints -------------------------------------------------------------------------
    def build_dataset(
        self,
        name: str,
        variant: str,
        episode_ids: list[int] | None = None,
        session_id: int | None = None,
        only_successful: bool = False,
    ) -> DatasetOut:
        body = {
            "name": name,
            "variant": variant,
            "episode_ids": episode_ids,
            "session_id": session_id,
            "only_successful": only_successful,
        }
        return self._one(DatasetOut, "POST", "/datasets", json=body)

    def datasets(self) -> list[DatasetOut]:
        return self._many(DatasetOut, "/datasets")

    def dataset(self, dataset_id: int) -> DatasetOut:
        return self._one(DatasetOut, "GET", f"/datasets/{dataset_id}")

    def wait_for_dataset(self, dataset_id: int, timeout_s: float = 1800.0) -> DatasetOut:
        return self._poll(
            lambda: self.dataset(dataset_id), lambda d: d.status != "building", timeout_s, "the dataset build"
        )

    def train(
        self, dataset_id: int, variant: str | None = None, preset: str = "smoke", steps: int | None = None
    ) -> JobOut:
        body = {"dataset_id": dataset_id, "variant": variant, "preset": preset, "steps": steps}
        return self._one(JobOut, "POST", "/jobs", json=body)

    def training_jobs(self) -> list[JobOut]:
        return self._many(JobOut, "/jobs", kind="train")

    def job(self, job_id: int) -> JobOut:
        return self._one(JobOut, "GET", f"/jobs/{job_id}")

    def cancel_job(self, job_id: int) -> JobOut:
        return self._one(JobOut, "POST", f"/jobs/{job_id}/cancel")

    def job_log(self, job_id: int) -> JobLog:
        return self._one(JobLog, "GET", f"/jobs/{job_id}/log")

    def job_events(self, job_id: int) -> Iterator[tuple[str, Any]]:
        """Server-sent events of a job: ``("log", line)``, ``("progress", dict)``, finally ``("end", dict)``."""
        kind = "message"
        timeout = httpx.Timeout(30.0, read=None)
        with self.http.stream("GET", f"{API}/jobs/{job_id}/events", timeout=timeout) as r:
            if r.status_code >= 400:
                r.read()
                raise FarmAPIError(r.status_code, str(r.json().get("detail", r.text)))
            for line in r.iter_lines():
                if line.startswith("event:"):
                    kind = line.split(":", 1)[1].strip()
                elif line.startswith("data:"):
                    data = line.split(":", 1)[1].strip()
                    yield kind, (data if kind == "log" else json.loads(data))
                    if kind == "end":
                        return

    def wait_for_job(self, job_id: int, on_event: Callable[[str, Any], None] | None = None) -> JobOut:
        """Follow the job's events to its end and return the finished job."""
        for kind, data in self.job_events(job_id):
            if on_event is not None:
                on_event(kind, data)
        return self.job(job_id)

    def checkpoints(self, job_id: int | None = None) -> list[CheckpointOut]:
        return self._many(CheckpointOut, "/checkpoints", job_id=job_id)

    # -- deployment ---------------------------------------------------------------------------------------
    def create_run(
        self,
        name: str,
        task: str,
        checkpoint_id: int | None = None,
        policy: str = "checkpoint",
        n_rollouts: int = 20,
        seed: int = 0,
    ) -> RunOut:
        body = {
            "name": name,
            "task": task,
            "policy": policy,
            "checkpoint_id": checkpoint_id,
            "n_rollouts": n_rollouts,
            "seed": seed,
        }
        return self._one(RunOut, "POST", "/deployment-runs", json=body)

    def start_run(self, run_id: int) -> RunOut:
        return self._one(RunOut, "POST", f"/deployment-runs/{run_id}/start")

    def stop_run(self, run_id: int) -> RunOut:
        return self._one(RunOut, "POST", f"/deployment-runs/{run_id}/stop")

    def run(self, run_id: int) -> RunOut:
        return self._one(RunOut, "GET", f"/deployment-runs/{run_id}")

    def wait_for_run(self, run_id: int, timeout_s: float = 3600.0) -> RunOut:
        return self._poll(lambda: self.run(run_id), lambda r: r.status in FINISHED_RUN, timeout_s, "the run")

    def rollouts(self, run_id: int) -> list[RolloutOut]:
        return self._many(RolloutOut, f"/deployment-runs/{run_id}/rollouts")

    def label_rollout(self, rollout_id: int, outcome: str | None, notes: str | None = None) -> RolloutOut:
        return self._one(RolloutOut, "PUT", f"/rollouts/{rollout_id}/label", json={"outcome": outcome, "notes": notes})

    def metrics(self, run_id: int) -> RunMetricsOut:
        return self._one(RunMetricsOut, "GET", f"/deployment-runs/{run_id}/metrics")
