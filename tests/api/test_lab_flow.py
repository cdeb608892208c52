"""The whole lab flow over real HTTP on the simulated rig: session -> two expert episodes -> labels ->
dataset -> smoke training -> deployment run with two rollouts -> metrics. Progress of the jobs is read
from their server-sent event streams."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.api.conftest import LiveServer, make_settings, run_server

TASK = "grape"
#: a smoke policy is not expected to succeed; rollouts are cut after this much simulated time
ROLLOUT_MAX_S = 3.0
TRAIN_STEPS = 4


@pytest.fixture(scope="module")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """This module's server preloads the policy stack, as ``farm serve`` does, to run checkpoints."""
    with run_server(make_settings(tmp_path_factory.mktemp("flow"), preload_policy=True)) as srv:
        yield srv


def _wait(api: httpx.Client, path: str, done: Any, timeout_s: float, what: str) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        body = api.get(path).json()
        if done(body):
            return dict(body)
        assert time.monotonic() < deadline, f"{what} did not finish in {timeout_s} s: {body}"
        time.sleep(0.5)


def _record_expert_episode(api: httpx.Client, session_id: int, seed: int) -> dict[str, Any]:
    r = api.post("/api/v1/episodes", json={"session_id": session_id, "operator": "expert", "seed": seed})
    assert r.status_code == 201, r.text
    ep = r.json()
    rig = _wait(api, "/api/v1/rig", lambda b: not b["operator_running"], 300, "the scripted expert")
    assert rig["operator_result"]["finished"], rig["operator_result"]
    saved = api.post(f"/api/v1/episodes/{ep['id']}/save")
    assert saved.status_code == 200, saved.text
    body = saved.json()
    assert body["status"] == "saved"
    body["expert"] = rig["operator_result"]
    return dict(body)


def _events(api: httpx.Client, path: str) -> list[tuple[str, str]]:
    """Read a job's event stream to its end."""
    got: list[tuple[str, str]] = []
    kind = ""
    with api.stream("GET", path, timeout=httpx.Timeout(30.0, read=900.0)) as resp:
        assert resp.status_code == 200
        for line in resp.iter_lines():
            if line.startswith("event:"):
                kind = line.split(":", 1)[1].strip()
            elif line.startswith("data:"):
                got.append((kind, line.split(":", 1)[1].strip()))
                if kind == "end":
                    break
    return got


def test_the_whole_lab_flow(live_server: LiveServer, api: httpx.Client, artifacts_dir: Path) -> None:
    report: dict[str, Any] = {}
    sess = api.post("/api/v1/sessions", json={"name": "flow", "task": TASK, "operator": "expert"}).json()

    # two expert demonstrations, labelled from the expert's outcome (a person would label by eye)
    episodes = [_record_expert_episode(api, sess["id"], seed) for seed in (0, 1)]
    for ep in episodes:
        success = bool(ep["expert"]["success"])
        r = api.put(f"/api/v1/episodes/{ep['id']}/label", json={"success": success})
        assert r.status_code == 200 and r.json()["success"] is success
    report["episodes"] = [{"id": e["id"], "expert": e["expert"]} for e in episodes]

    # dataset build in a worker process
    r = api.post(
        "/api/v1/datasets",
        json={"name": "flow-farm", "variant": "farm", "episode_ids": [e["id"] for e in episodes]},
    )
    assert r.status_code == 202, r.text
    ds = r.json()
    assert ds["status"] == "building" and ds["job_id"]
    events = _events(api, f"/api/v1/jobs/{ds['job_id']}/events")
    end = json.loads(events[-1][1])
    assert end["status"] == "succeeded", (end, [e for e in events if e[0] == "log"][-10:])
    ds = api.get(f"/api/v1/datasets/{ds['id']}").json()
    assert ds["status"] == "ready", ds
    assert sorted(ds["episode_ids"]) == sorted(e["id"] for e in episodes)
    report["dataset"] = ds

    # smoke training in a worker process, progress over server-sent events
    r = api.post("/api/v1/jobs", json={"dataset_id": ds["id"], "preset": "smoke", "steps": TRAIN_STEPS})
    assert r.status_code == 202, r.text
    job = r.json()
    events = _events(api, f"/api/v1/jobs/{job['id']}/events")
    kinds = {k for k, _ in events}
    assert {"progress", "end"} <= kinds
    end = json.loads(events[-1][1])
    assert end["status"] == "succeeded", (end, [e for e in events if e[0] == "log"][-10:])
    assert end["progress"] == 1.0
    cks = api.get("/api/v1/checkpoints", params={"job_id": job["id"]}).json()
    assert cks, "the training job registered no checkpoint"
    ck = max(cks, key=lambda c: c["step"] or 0)
    assert Path(ck["path"]).is_dir()
    report["training"] = {"job": end, "checkpoint": ck}

    # a deployment run with two rollouts on the rig, then labels and metrics
    r = api.post(
        "/api/v1/deployment-runs",
        json={
            "name": "flow-run",
            "task": TASK,
            "policy": "checkpoint",
            "checkpoint_id": ck["id"],
            "n_rollouts": 2,
            "max_duration_s": ROLLOUT_MAX_S,
        },
    )
    assert r.status_code == 201, r.text
    run = r.json()
    r = api.post(f"/api/v1/deployment-runs/{run['id']}/start")
    assert r.status_code == 200, r.text
    run = _wait(
        api, f"/api/v1/deployment-runs/{run['id']}", lambda b: b["status"] not in ("created", "running"), 900, "run"
    )
    assert run["status"] == "completed", run
    rollouts = api.get(f"/api/v1/deployment-runs/{run['id']}/rollouts").json()
    assert [r["index"] for r in rollouts] == [0, 1]
    for ro in rollouts:
        assert ro["outcome_auto"] in ("success", "failure")
        assert ro["force_trace"], "a rollout without a force trace"
    flipped = "failure" if rollouts[0]["outcome_auto"] == "success" else "success"
    r = api.put(f"/api/v1/rollouts/{rollouts[0]['id']}/label", json={"outcome": flipped, "notes": "by eye"})
    assert r.status_code == 200 and r.json()["outcome"] == flipped
    metrics = api.get(f"/api/v1/deployment-runs/{run['id']}/metrics").json()
    expected = [flipped, rollouts[1]["outcome_auto"]].count("success")
    assert metrics["n_rollouts"] == 2 and metrics["n_labelled"] == 2
    assert metrics["n_success"] == expected
    assert metrics["success_rate"] == expected / 2
    lo, hi = metrics["ci95"]
    assert 0.0 <= lo <= metrics["success_rate"] <= hi <= 1.0
    assert metrics["w1_n"] is not None and metrics["w1_n"] >= 0.0
    report["run"] = {"run": run, "metrics": metrics}
    (artifacts_dir / "lab_flow.json").write_text(json.dumps(report, indent=2, default=str))
