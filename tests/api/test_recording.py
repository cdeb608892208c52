"""Recording over real HTTP on the simulated rig: one recording at a time, save/discard/stop, labels,
notes, delete to the trash and undo, MCAP download, e-stop during a recording."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.api.conftest import LiveServer

MCAP_MAGIC = b"\x89MCAP0\r\n"

pytestmark = pytest.mark.usefixtures("reset_rig")


def _session(api: httpx.Client, task: str = "grape") -> dict[str, Any]:
    r = api.post("/api/v1/sessions", json={"name": "pytest session", "task": task, "operator": "expert"})
    assert r.status_code == 201, r.text
    return dict(r.json())


def _wait_recording(api: httpx.Client, seconds: float) -> None:
    """Let the recording run ``seconds`` (while checking the rig reports it)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        assert api.get("/api/v1/rig").json()["state"] == "recording"
        time.sleep(0.2)


def test_two_clients_starting_a_recording_at_once_one_gets_409(live_server: LiveServer) -> None:
    with live_server.client() as a:
        sess = _session(a)
    barrier = threading.Barrier(2)
    results: list[httpx.Response] = []

    def start() -> None:
        with live_server.client() as c:
            barrier.wait()
            results.append(c.post("/api/v1/episodes", json={"session_id": sess["id"], "operator": "alice"}))

    threads = [threading.Thread(target=start) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    codes = sorted(r.status_code for r in results)
    assert codes == [201, 409], [(r.status_code, r.text) for r in results]
    conflict = next(r for r in results if r.status_code == 409)
    assert conflict.json()["detail"]
    started = next(r for r in results if r.status_code == 201).json()
    with live_server.client() as a:
        # a third start while recording is refused as well, and nothing about the first changes
        r = a.post("/api/v1/episodes", json={"session_id": sess["id"], "operator": "bob"})
        assert r.status_code == 409 and "recording" in r.json()["detail"]
        _wait_recording(a, 1.0)
        saved = a.post(f"/api/v1/episodes/{started['id']}/save")
        assert saved.status_code == 200, saved.text
        body = saved.json()
        assert body["status"] == "saved"
        eps = a.get("/api/v1/episodes", params={"session_id": sess["id"]}).json()
        assert [e["id"] for e in eps] == [started["id"]]  # the refused starts left no rows


def test_person_episode_lifecycle_label_notes_trash_and_undo(live_server: LiveServer, api: httpx.Client) -> None:
    sess = _session(api)
    ep = api.post("/api/v1/episodes", json={"session_id": sess["id"], "operator": "alice"}).json()
    assert ep["status"] == "recording"
    assert api.get("/api/v1/rig").json()["episode_id"] == ep["id"]
    _wait_recording(api, 1.5)
    live = api.get("/api/v1/rig").json()["live_stats"]
    assert live and all(s["count"] > 0 for s in live.values()), live
    t0 = time.perf_counter()
    saved = api.post(f"/api/v1/episodes/{ep['id']}/save").json()
    assert time.perf_counter() - t0 < 2.0
    assert saved["status"] == "saved" and saved["duration_s"] > 0.1  # rig (simulation) seconds
    streams = saved["stream_stats"]["streams"]
    assert {"camera", "tactile", "pose", "gripper"} <= set(streams), streams
    assert all(s["count"] > 0 for s in streams.values())
    folder = Path(saved["path"])
    assert (folder / "episode.json").is_file()

    # label, notes
    r = api.put(f"/api/v1/episodes/{ep['id']}/label", json={"success": True})
    assert r.status_code == 200 and r.json()["success"] is True
    r = api.patch(f"/api/v1/episodes/{ep['id']}", json={"notes": "grape kept intact"})
    assert r.json()["notes"] == "grape kept intact" and r.json()["success"] is True

    # download the raw episode
    r = api.get(f"/api/v1/episodes/{ep['id']}/mcap")
    assert r.status_code == 200 and r.content.startswith(MCAP_MAGIC)

    # delete moves the files to the trash, hides the episode; restore undoes both
    r = api.delete(f"/api/v1/episodes/{ep['id']}")
    assert r.status_code == 200 and r.json()["deleted_at"]
    assert not folder.exists()
    trash = live_server.settings.resolved_data_dir() / "trash"
    assert any(p.name.startswith(f"episode-{ep['id']}-") for p in trash.iterdir())
    ids = [e["id"] for e in api.get("/api/v1/episodes").json()]
    assert ep["id"] not in ids
    assert ep["id"] in [e["id"] for e in api.get("/api/v1/episodes", params={"include_deleted": True}).json()]
    assert api.get(f"/api/v1/episodes/{ep['id']}/mcap").status_code == 409
    assert api.delete(f"/api/v1/episodes/{ep['id']}").status_code == 409
    r = api.post(f"/api/v1/episodes/{ep['id']}/restore")
    assert r.status_code == 200 and r.json()["deleted_at"] is None
    assert (folder / "episode.json").is_file()
    assert api.get(f"/api/v1/episodes/{ep['id']}/mcap").content.startswith(MCAP_MAGIC)


def test_discard_removes_the_files_and_stop_keeps_them_incomplete(api: httpx.Client) -> None:
    sess = _session(api)
    ep = api.post("/api/v1/episodes", json={"session_id": sess["id"], "operator": "alice"}).json()
    _wait_recording(api, 0.5)
    r = api.post(f"/api/v1/episodes/{ep['id']}/discard")
    assert r.status_code == 200 and r.json()["status"] == "discarded"
    assert not Path(ep["path"]).exists()
    assert api.post(f"/api/v1/episodes/{ep['id']}/save").status_code == 409  # not recording any more

    ep2 = api.post("/api/v1/episodes", json={"session_id": sess["id"], "operator": "alice"}).json()
    assert ep2["index"] == ep["index"] + 1
    _wait_recording(api, 0.5)
    r = api.post(f"/api/v1/episodes/{ep2['id']}/stop")
    assert r.status_code == 200 and r.json()["status"] == "incomplete"
    assert (Path(r.json()["path"]) / "episode.json").is_file()
    assert api.get("/api/v1/rig").json()["state"] == "idle"


def test_estop_during_a_recording_keeps_the_episode_as_incomplete(api: httpx.Client) -> None:
    sess = _session(api)
    ep = api.post("/api/v1/episodes", json={"session_id": sess["id"], "operator": "alice"}).json()
    _wait_recording(api, 0.5)
    assert api.post("/api/v1/rig/estop").json()["state"] == "estopped"
    deadline = time.monotonic() + 10
    while api.get(f"/api/v1/episodes/{ep['id']}").json()["status"] == "recording" and time.monotonic() < deadline:
        time.sleep(0.05)
    got = api.get(f"/api/v1/episodes/{ep['id']}").json()
    assert got["status"] == "incomplete"
    assert (Path(got["path"]) / "episode.json").is_file()
    assert api.post(f"/api/v1/episodes/{ep['id']}/save").status_code == 409
    assert api.post("/api/v1/rig/reset").json()["state"] == "idle"


def test_expert_episode_runs_the_scripted_expert_on_the_task(api: httpx.Client) -> None:
    sess = _session(api)
    r = api.post("/api/v1/episodes", json={"session_id": sess["id"], "operator": "expert", "seed": 3})
    assert r.status_code == 201, r.text
    ep = r.json()
    _wait_recording(api, 2.0)
    assert api.get("/api/v1/rig").json()["operator_running"] is True
    saved = api.post(f"/api/v1/episodes/{ep['id']}/save").json()  # ends the expert early: a short demo
    assert saved["status"] == "saved", saved
    streams = saved["stream_stats"]["streams"]
    assert {"camera", "tactile", "pose"} <= set(streams), streams
    assert saved["stream_stats"]["notes"]["seed"] == 3


def test_bad_requests_change_nothing(api: httpx.Client) -> None:
    before = api.get("/api/v1/episodes", params={"include_deleted": True}).json()
    assert api.post("/api/v1/episodes", json={"session_id": 999999}).status_code == 404
    assert api.post("/api/v1/episodes", json={"session_id": "x"}).status_code == 422
    assert api.post("/api/v1/sessions", json={"name": "s", "task": "juggling"}).status_code == 422
    # a NUL character fits neither a file path nor a PostgreSQL text column: refused up front, with why
    for path, body in (
        ("/api/v1/sessions", {"name": "a\x00b", "task": "grape"}),
        ("/api/v1/checkpoints", {"path": "/tmp/\x00"}),
    ):
        r = api.post(path, json=body)
        assert r.status_code == 422 and "NUL" in r.text, r.text
    assert api.get("/api/v1/episodes/999999").status_code == 404
    assert api.put("/api/v1/episodes/999999/label", json={"success": True}).status_code == 404
    closed = _session(api)
    assert api.post(f"/api/v1/sessions/{closed['id']}/close").status_code == 200
    r = api.post("/api/v1/episodes", json={"session_id": closed["id"]})
    assert r.status_code == 409 and "closed" in r.json()["detail"]
    assert api.get("/api/v1/episodes", params={"include_deleted": True}).json() == before
    assert api.get("/api/v1/rig").json()["state"] == "idle"
