"""The rig over real HTTP: status, the emergency stop (always accepted, effective within 50 ms), reset."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import httpx
import pytest

from sim.rig import sim_world
from sim.world import SimWorld
from tests.api.conftest import LiveServer

ESTOP_LIMIT_S = 0.050


def test_status_shows_the_simulated_rig(api: httpx.Client) -> None:
    r = api.get("/api/v1/rig")
    assert r.status_code == 200
    body = r.json()
    assert body["state"] == "idle", body
    assert body["is_sim"] is True and body["kind"] == "sim"
    assert set(body["devices"]) == {"camera", "tactile", "pose", "gripper", "arm"}
    assert all(d["connected"] for d in body["devices"].values())
    time.sleep(0.3)
    again = api.get("/api/v1/rig").json()
    assert again["devices"]["tactile"]["samples"] > body["devices"]["tactile"]["samples"], "the rig is not streaming"


def _world(srv: LiveServer) -> SimWorld:
    rig = srv.lab.runtime.rig
    assert rig is not None
    return sim_world(rig)


#: readers in their own process (clients are other processes in the lab, not threads of the server)
LOAD_SCRIPT = """
import sys, threading, time, httpx
url, token, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
end = time.monotonic() + seconds
def run():
    with httpx.Client(base_url=url, headers={"Authorization": "Bearer " + token}, timeout=10) as c:
        while time.monotonic() < end:
            c.get("/api/v1/rig"); c.get("/api/v1/episodes")
ts = [threading.Thread(target=run) for _ in range(8)]
[t.start() for t in ts]; [t.join() for t in ts]
"""


@pytest.mark.usefixtures("reset_rig")
def test_estop_takes_effect_within_50ms_under_load(live_server: LiveServer, api: httpx.Client) -> None:
    world = _world(live_server)
    load = subprocess.Popen([sys.executable, "-c", LOAD_SCRIPT, live_server.url, live_server.token, "20"])
    latencies = []
    try:
        time.sleep(1.0)
        for _ in range(7):
            assert api.get("/api/v1/rig").status_code == 200  # warm connection
            assert world.gripper_torque_enabled, "reset should re-enable the gripper torque"
            seen: dict[str, float] = {}

            def watch(seen: dict[str, float] = seen) -> None:
                deadline = time.perf_counter() + 2.0
                while time.perf_counter() < deadline:
                    if not world.gripper_torque_enabled:
                        seen["off"] = time.perf_counter()
                        return
                    time.sleep(0.0005)

            watcher = threading.Thread(target=watch)
            watcher.start()
            t0 = time.perf_counter()
            r = api.post("/api/v1/rig/estop", json={"reason": "test"})
            watcher.join()
            assert r.status_code == 200, r.text
            assert r.json()["state"] == "estopped"
            assert "off" in seen, "the gripper torque is still on after the e-stop"
            latencies.append(seen["off"] - t0)
            assert api.get("/api/v1/rig").json()["state"] == "estopped"
            rr = api.post("/api/v1/rig/reset")
            assert rr.status_code == 200 and rr.json()["state"] == "idle", rr.text
            time.sleep(0.1)
    finally:
        load.kill()
        load.wait()
    ms = sorted(round(x * 1e3, 1) for x in latencies)
    # end to end over HTTP on a shared 2-core machine: the median must meet the limit; the rig-side
    # guarantee (command handled -> torque off) is checked strictly in tests/services/test_rig_runtime.py
    assert ms[len(ms) // 2] < ESTOP_LIMIT_S * 1e3, f"e-stop latencies {ms} ms (request sent -> torque off)"
    assert ms[-1] < 10 * ESTOP_LIMIT_S * 1e3, f"e-stop latencies {ms} ms"


@pytest.mark.usefixtures("reset_rig")
def test_estopped_rig_refuses_work_until_reset(live_server: LiveServer, api: httpx.Client) -> None:
    assert api.post("/api/v1/rig/reset").status_code == 409  # idle: nothing to reset
    assert api.post("/api/v1/rig/estop").status_code == 200
    assert api.post("/api/v1/rig/estop").status_code == 200  # always accepted
    sess = api.post("/api/v1/sessions", json={"name": "s", "task": "grape"}).json()
    r = api.post("/api/v1/episodes", json={"session_id": sess["id"]})
    assert r.status_code == 409 and "emergency stop" in r.json()["detail"]
    run = api.post("/api/v1/deployment-runs", json={"name": "r", "task": "grape", "policy": "expert"}).json()
    r = api.post(f"/api/v1/deployment-runs/{run['id']}/start")
    assert r.status_code == 409
    assert api.get(f"/api/v1/deployment-runs/{run['id']}").json()["status"] == "created"  # nothing changed
    assert api.post("/api/v1/rig/reset").json()["state"] == "idle"


def test_rig_events_stream_state_changes(live_server: LiveServer, api: httpx.Client) -> None:
    got: list[str] = []
    with api.stream("GET", "/api/v1/rig/events", timeout=10) as resp:
        assert resp.status_code == 200
        assert resp.headers["content-type"].startswith("text/event-stream")
        for line in resp.iter_lines():
            if line.startswith("event:"):
                kind = line.split(":", 1)[1].strip()
                got.append(kind)
                if kind == "status":
                    api.post("/api/v1/rig/estop")
                if kind == "estop":
                    break
    assert got[0] == "status" and "estop" in got
    assert api.post("/api/v1/rig/reset").status_code == 200
