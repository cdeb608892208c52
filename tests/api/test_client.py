"""The Python client against the real server, and job progress as server-sent events."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

from app.client import FarmAPIError, FarmClient
from app.db.models import Job, JobKind
from tests.api.conftest import LiveServer

PROGRESS_SCRIPT = r"""
import sys, time
from app.jobs.events import EventWriter
events = EventWriter.from_env()
for i in range(1, 6):
    events.progress(i, 5)
    events.metric(i, {"loss": 1.0 / i})
    print(f"log line {i}", file=sys.stderr, flush=True)
    time.sleep(0.1)
events.result({"done": True})
"""


@pytest.fixture()
def client(live_server: LiveServer) -> FarmClient:
    return FarmClient(live_server.url, live_server.token)


@pytest.mark.usefixtures("reset_rig")
def test_client_records_labels_and_trashes_an_episode(client: FarmClient, tmp_path: Path) -> None:
    assert client.health().status == "ok"
    assert client.whoami().name == "pytest"
    assert {t.name for t in client.tasks()} == {"plant", "grape", "screw"}
    sess = client.create_session("client", task="screw", operator="alice")
    ep = client.start_episode(sess.id)
    assert ep.operator == "alice" and ep.status == "recording"
    assert client.rig().state == "recording"
    time.sleep(0.5)
    ep = client.save_episode(ep.id)
    assert ep.status == "saved"
    assert client.label_episode(ep.id, success=False).success is False
    assert client.set_episode_notes(ep.id, "slipped").notes == "slipped"
    path = client.download_mcap(ep.id, tmp_path / "ep.mcap")
    assert path.read_bytes().startswith(b"\x89MCAP0\r\n")
    assert client.delete_episode(ep.id).deleted_at is not None
    assert ep.id not in [e.id for e in client.episodes(session_id=sess.id)]
    assert client.restore_episode(ep.id).deleted_at is None
    with pytest.raises(FarmAPIError) as err:
        client.save_episode(ep.id)
    assert err.value.status_code == 409
    assert client.estop("client test").state == "estopped"
    assert client.reset().state == "idle"


def test_client_without_token_gets_401(live_server: LiveServer) -> None:
    anon = FarmClient(live_server.url, None)
    assert anon.health().status == "ok"
    with pytest.raises(FarmAPIError) as err:
        anon.rig()
    assert err.value.status_code == 401


def test_login_exchange(live_server: LiveServer) -> None:
    from app.db.models import TokenKind
    from app.services.tokens import create_token

    with live_server.lab.db.session() as s:
        login = create_token(s, "login", kind=TokenKind.login)
    c = FarmClient.login(live_server.url, login)
    assert c.whoami().kind == "api"


def test_job_progress_and_logs_stream_as_server_sent_events(live_server: LiveServer, client: FarmClient) -> None:
    lab = live_server.lab
    with lab.db.session() as s:
        job = Job(
            kind=JobKind.train,
            command=[sys.executable, "-c", PROGRESS_SCRIPT],
            out_dir=str(lab.data_dir / "jobs" / "sse"),
        )
        s.add(job)
        s.flush()
        job_id = job.id
    lab.job_manager.submit(job_id)
    events = list(client.job_events(job_id))
    kinds = [k for k, _ in events]
    assert kinds[-1] == "end"
    progress = [d["progress"] for k, d in events if k == "progress"]
    assert progress == sorted(progress) and progress[-1] == 1.0
    assert any(0 < p < 1 for p in progress), progress
    logs = [d for k, d in events if k == "log"]
    assert [f"log line {i}" for i in range(1, 6)] == [x for x in logs if x.startswith("log line")]
    end = events[-1][1]
    assert end["status"] == "succeeded" and end["result"] == {"done": True}
    # a finished job replays its stored log and end event
    again = list(client.job_events(job_id))
    assert again[-1][0] == "end" and any(d == "log line 5" for k, d in again if k == "log")
    assert "log line 3" in client.job_log(job_id).lines
    with pytest.raises(FarmAPIError) as err:
        client.cancel_job(job_id)
    assert err.value.status_code == 409
