"""Shipped policies in the server: registered as checkpoints at start (once, across restarts), and a
deployment run of one completes on the simulated rig without the dataset it was trained on."""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

import httpx

from farm_core.policy.shipped import ship_checkpoint
from tests.api.conftest import make_settings, run_server
from tests.policy.test_shipped import train_tiny_checkpoint


def _wait_run(api: httpx.Client, run_id: int, timeout_s: float = 600) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        body: dict[str, Any] = api.get(f"/api/v1/deployment-runs/{run_id}").json()
        if body["status"] not in ("created", "running"):
            return body
        assert time.monotonic() < deadline, f"the run did not finish in {timeout_s} s: {body}"
        time.sleep(0.3)


def _shipped_rows(api: httpx.Client) -> list[dict[str, Any]]:
    r = api.get("/api/v1/checkpoints")
    assert r.status_code == 200, r.text
    return [c for c in r.json() if c["shipped"]]


def test_shipped_policies_are_registered_once_and_deployable(tmp_path: Path) -> None:
    machine_a = tmp_path / "machine-a"
    shipped = tmp_path / "shipped"
    ship_checkpoint(train_tiny_checkpoint(machine_a), "farm-synthetic", root=shipped, record={"steps": 2})
    shutil.rmtree(machine_a)  # the server's machine has the shipped folder only
    (tmp_path / "server").mkdir()
    settings = make_settings(tmp_path / "server", preload_policy=True, shipped_dir=shipped)

    with run_server(settings) as srv, srv.client() as api:
        (row,) = _shipped_rows(api)
        assert row["path"] == "shipped:farm-synthetic" and row["name"] == "FARM synthetic (shipped)"
        assert row["variant"] == "farm" and row["task"] == "synthetic" and row["step"] == 2
        assert row["job_id"] is None and row["metrics"]["training"] == {"steps": 2}
        assert api.get(f"/api/v1/checkpoints/{row['id']}").json()["shipped"] is True
        # the reference is not a folder of the server: registering it by hand stays refused
        assert api.post("/api/v1/checkpoints", json={"path": "shipped:farm-synthetic"}).status_code == 422

        r = api.post(
            "/api/v1/deployment-runs",
            json={
                "name": "shipped-run",
                "task": "grape",
                "policy": "checkpoint",
                "checkpoint_id": row["id"],
                "n_rollouts": 1,
                "max_duration_s": 0.3,
            },
        )
        assert r.status_code == 201, r.text
        run_id = r.json()["id"]
        r = api.post(f"/api/v1/deployment-runs/{run_id}/start")
        assert r.status_code == 200, r.text
        run = _wait_run(api, run_id)
        assert run["status"] == "completed", run
        (ro,) = api.get(f"/api/v1/deployment-runs/{run_id}/rollouts").json()
        assert ro["outcome_auto"] in ("success", "failure") and ro["force_trace"]

    with run_server(settings) as srv, srv.client() as api:  # a restart registers nothing twice
        (again,) = _shipped_rows(api)
        assert again["id"] == row["id"] and again["name"] == row["name"]
