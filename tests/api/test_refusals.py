"""Bad requests over real HTTP get a 4xx with a message and change nothing: no row, no job, no file, no
rig state. Each case here was answered 200/202 or 500 before, or left something behind."""

from __future__ import annotations

import shutil
import threading
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.db.models import AuditEvent, Dataset, DatasetStatus, DemoSession, Episode, Job, TokenKind
from app.services.tokens import create_token
from tests.api.conftest import LiveServer

pytestmark = pytest.mark.usefixtures("reset_rig")


def _session(api: httpx.Client) -> dict[str, Any]:
    r = api.post("/api/v1/sessions", json={"name": "refusals", "task": "grape", "operator": "ana"})
    assert r.status_code == 201, r.text
    return dict(r.json())


def _count(live_server: LiveServer, model: Any) -> int:
    with live_server.lab.db.session() as s:
        return len(list(s.query(model)))


def _recorded_episode(api: httpx.Client, session_id: int, action: str) -> dict[str, Any]:
    ep = api.post("/api/v1/episodes", json={"session_id": session_id, "operator": "ana"})
    assert ep.status_code == 201, ep.text
    done = api.post(f"/api/v1/episodes/{ep.json()['id']}/{action}")
    assert done.status_code == 200, done.text
    return dict(done.json())


def test_closing_a_closed_session_is_a_conflict(live_server: LiveServer, api: httpx.Client) -> None:
    sess = _session(api)
    assert api.post(f"/api/v1/sessions/{sess['id']}/close").status_code == 200
    audits = _count(live_server, AuditEvent)
    again = api.post(f"/api/v1/sessions/{sess['id']}/close")
    assert again.status_code == 409 and "already closed" in again.json()["detail"]
    assert _count(live_server, AuditEvent) == audits


def test_a_discarded_or_trashed_episode_takes_no_label_and_notes_are_never_null(
    live_server: LiveServer, api: httpx.Client
) -> None:
    sess = _session(api)
    discarded = _recorded_episode(api, sess["id"], "discard")
    r = api.put(f"/api/v1/episodes/{discarded['id']}/label", json={"success": True})
    assert r.status_code == 409 and "discarded" in r.json()["detail"]
    saved = _recorded_episode(api, sess["id"], "save")
    assert api.patch(f"/api/v1/episodes/{saved['id']}", json={"notes": "grape slipped"}).status_code == 200
    r = api.patch(f"/api/v1/episodes/{saved['id']}", json={"notes": None})
    assert r.status_code == 422 and "notes" in r.json()["detail"]
    assert api.get(f"/api/v1/episodes/{saved['id']}").json()["notes"] == "grape slipped"
    assert api.delete(f"/api/v1/episodes/{saved['id']}").status_code == 200
    r = api.put(f"/api/v1/episodes/{saved['id']}/label", json={"success": False})
    assert r.status_code == 409 and "trash" in r.json()["detail"]
    assert api.get(f"/api/v1/episodes/{saved['id']}").json()["success"] is None


def test_restoring_an_episode_whose_trash_folder_is_gone_is_a_conflict(
    live_server: LiveServer, api: httpx.Client
) -> None:
    sess = _session(api)
    saved = _recorded_episode(api, sess["id"], "save")
    trashed = api.delete(f"/api/v1/episodes/{saved['id']}")
    assert trashed.status_code == 200
    trash = live_server.lab.episodes.get_episode(saved["id"]).trash_path
    assert trash is not None
    shutil.rmtree(trash)  # someone emptied the trash by hand
    r = api.post(f"/api/v1/episodes/{saved['id']}/restore")
    assert r.status_code == 409 and "no longer in the trash" in r.json()["detail"]
    ep = live_server.lab.episodes.get_episode(saved["id"])
    assert ep.deleted_at is not None and ep.path is not None and not Path(ep.path).exists()


def test_a_dataset_is_named_by_episodes_or_by_an_existing_session(live_server: LiveServer, api: httpx.Client) -> None:
    sess = _session(api)
    saved = _recorded_episode(api, sess["id"], "save")
    before = _count(live_server, Dataset), _count(live_server, Job)
    both = {"name": "d", "variant": "farm", "episode_ids": [saved["id"]], "session_id": sess["id"]}
    r = api.post("/api/v1/datasets", json=both)
    assert r.status_code == 422 and "not both" in r.json()["detail"]
    r = api.post("/api/v1/datasets", json={"name": "d", "variant": "farm", "session_id": 999999})
    assert r.status_code == 404 and "session 999999" in r.json()["detail"]
    assert (_count(live_server, Dataset), _count(live_server, Job)) == before


def test_training_another_variant_than_the_dataset_is_refused_before_a_job(
    live_server: LiveServer, api: httpx.Client, tmp_path: Path
) -> None:
    sess = _session(api)
    with live_server.lab.db.session() as s:  # a built dataset, as a finished build job leaves it
        task_id = s.get(DemoSession, sess["id"]).task_id  # type: ignore[union-attr]
        ds = Dataset(name="built", variant="farm", task_id=task_id, status=DatasetStatus.ready, path=str(tmp_path))
        s.add(ds)
        s.flush()
        ds_id = ds.id
    jobs = _count(live_server, Job)
    r = api.post("/api/v1/jobs", json={"dataset_id": ds_id, "variant": "vision-only", "preset": "smoke"})
    assert r.status_code == 422 and "'farm' dataset" in r.json()["detail"]
    assert _count(live_server, Job) == jobs
    assert not (live_server.settings.data_dir / "jobs" / str(jobs + 1)).exists()


@pytest.mark.parametrize("path", ["~no-such-user-here/ckpt", "/tmp/" + "x" * 300])
def test_an_unreadable_checkpoint_path_is_a_422_not_a_500(api: httpx.Client, path: str) -> None:
    r = api.post("/api/v1/checkpoints", json={"path": path})
    assert r.status_code == 422 and "cannot be read" in r.json()["detail"]


def test_a_run_whose_checkpoint_is_gone_does_not_start(
    live_server: LiveServer, api: httpx.Client, tmp_path: Path
) -> None:
    folder = live_server.settings.data_dir / "imports" / "ckpt"
    folder.mkdir(parents=True)
    (folder / "model.safetensors").write_bytes(b"")
    (folder / "config.json").write_text("{}")
    outside = tmp_path / "ckpt"
    shutil.copytree(folder, outside)
    refused = api.post("/api/v1/checkpoints", json={"path": str(outside), "variant": "farm"})
    assert refused.status_code == 422 and "outside the folders" in refused.json()["detail"], refused.text
    ck = api.post("/api/v1/checkpoints", json={"path": str(folder), "variant": "farm"})
    assert ck.status_code == 201, ck.text
    body = {"name": "gone", "task": "grape", "policy": "checkpoint", "checkpoint_id": ck.json()["id"], "n_rollouts": 1}
    run = api.post("/api/v1/deployment-runs", json=body)
    assert run.status_code == 201, run.text
    shutil.rmtree(folder)
    r = api.post(f"/api/v1/deployment-runs/{run.json()['id']}/start")
    assert r.status_code == 503 and "not there" in r.json()["detail"]
    assert api.get(f"/api/v1/deployment-runs/{run.json()['id']}").json()["status"] == "created"  # can start later
    assert api.get("/api/v1/rig").json()["state"] == "idle"


def test_one_login_token_exchanged_twice_at_once_gives_one_api_token(live_server: LiveServer) -> None:
    with live_server.lab.db.session() as s:
        secret = create_token(s, "twice", kind=TokenKind.login)
    barrier = threading.Barrier(2)
    codes: list[int] = []

    def exchange() -> None:
        with live_server.client(token=secret) as c:
            barrier.wait()
            codes.append(c.post("/api/v1/auth/login").status_code)

    threads = [threading.Thread(target=exchange) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(codes) == [200, 401]


def test_an_episode_in_a_dataset_being_built_stays(live_server: LiveServer, api: httpx.Client) -> None:
    sess = _session(api)
    saved = _recorded_episode(api, sess["id"], "save")
    with live_server.lab.db.session() as s:
        ep = s.get(Episode, saved["id"])
        assert ep is not None and ep.session is not None
        ds = Dataset(name="in build", variant="farm", task_id=ep.session.task_id, status=DatasetStatus.building)
        ds.episodes = [ep]
        s.add(ds)
        s.flush()
        ds_id = ds.id
    r = api.delete(f"/api/v1/episodes/{saved['id']}")
    assert r.status_code == 409 and f"[{ds_id}]" in r.json()["detail"]
    ep_now = live_server.lab.episodes.get_episode(saved["id"])
    assert ep_now.deleted_at is None and ep_now.path is not None and Path(ep_now.path).is_dir()


def test_a_delete_the_database_does_not_take_puts_the_files_back(
    live_server: LiveServer, api: httpx.Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    sess = _session(api)
    saved = _recorded_episode(api, sess["id"], "save")
    folder = Path(live_server.lab.episodes.get_episode(saved["id"]).path or "")
    files = sorted(p.name for p in folder.iterdir())

    def failing_audit(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError("database is locked")

    monkeypatch.setattr("app.services.episodes.add_audit", failing_audit)
    with pytest.raises(RuntimeError, match="locked"):
        live_server.lab.episodes.delete_episode("pytest", saved["id"])
    monkeypatch.undo()
    assert sorted(p.name for p in folder.iterdir()) == files  # where the row says they are
    assert live_server.lab.episodes.get_episode(saved["id"]).deleted_at is None
    assert api.delete(f"/api/v1/episodes/{saved['id']}").status_code == 200  # and it can be deleted after all
    assert api.post(f"/api/v1/episodes/{saved['id']}/restore").status_code == 200


@pytest.mark.parametrize(
    ("path", "body", "field"),
    [
        ("/api/v1/deployment-runs", {"name": "r", "task": "grape", "policy": "expert", "seed": False}, "seed"),
        (
            "/api/v1/deployment-runs",
            {"name": "r", "task": "grape", "policy": "expert", "n_rollouts": "3"},
            "n_rollouts",
        ),
        (
            "/api/v1/deployment-runs",
            {"name": "r", "task": "grape", "policy": "expert", "max_duration_s": 5e-324},
            "max_duration_s",
        ),
        ("/api/v1/deployment-runs", {"name": "   ", "task": "grape", "policy": "expert"}, "name"),
        ("/api/v1/sessions", {"name": " \t ", "task": "grape"}, "name"),
    ],
)
def test_loose_bodies_are_refused_and_create_nothing(
    live_server: LiveServer, api: httpx.Client, path: str, body: dict[str, Any], field: str
) -> None:
    before = {m: _count(live_server, m) for m in (DemoSession, AuditEvent)}
    runs = len(api.get("/api/v1/deployment-runs").json())
    r = api.post(path, json=body)
    assert r.status_code == 422 and field in r.json()["detail"], r.text
    assert {m: _count(live_server, m) for m in (DemoSession, AuditEvent)} == before
    assert len(api.get("/api/v1/deployment-runs").json()) == runs


def test_a_label_takes_a_boolean_only_and_names_are_stripped(live_server: LiveServer, api: httpx.Client) -> None:
    r = api.post("/api/v1/sessions", json={"name": "  strict one  ", "task": "grape", "operator": " ana "})
    assert r.status_code == 201, r.text
    assert (r.json()["name"], r.json()["operator"]) == ("strict one", "ana")
    saved = _recorded_episode(api, r.json()["id"], "save")
    bad = api.put(f"/api/v1/episodes/{saved['id']}/label", json={"success": 0})
    assert bad.status_code == 422 and "success" in bad.json()["detail"], bad.text
    assert api.get(f"/api/v1/episodes/{saved['id']}").json()["success"] is None
    good = api.put(f"/api/v1/episodes/{saved['id']}/label", json={"success": True})
    assert good.status_code == 200 and good.json()["success"] is True
