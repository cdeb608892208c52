"""``kill -9`` of the server during a recording: no saved episode is lost, the database is consistent
after the restart, the interrupted episode is readable and marked incomplete."""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

from tests.api.conftest import TEST_RIG_TOML, free_port

URL_RE = re.compile(r"http://127\.0\.0\.1:(\d+)/\?token=(\S+)")


@contextmanager
def farm_serve(root: Path) -> Iterator[tuple[subprocess.Popen[bytes], str, str]]:
    """``farm serve`` as its own process; yields (process, base URL, api token)."""
    env = {
        **os.environ,
        "FARM_DATABASE_URL": f"sqlite:///{root / 'farm.db'}",
        "FARM_DATA_DIR": str(root / "data"),
        "FARM_DASHBOARD_DIR": str(root / "no-dashboard"),
    }
    port = free_port()
    out = (root / f"serve-{port}.out").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli.main", "serve", "--rig", str(root / "rig.toml"), "--port", str(port)],
        stdout=out,
        stderr=subprocess.STDOUT,
        env=env,
    )
    try:
        url, login = "", ""
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            m = URL_RE.search((root / f"serve-{port}.out").read_text(errors="replace"))
            if m:
                url, login = f"http://127.0.0.1:{m.group(1)}", m.group(2)
                try:
                    if httpx.get(f"{url}/api/v1/health", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
            assert proc.poll() is None, (root / f"serve-{port}.out").read_text()
            time.sleep(0.2)
        else:
            raise AssertionError("farm serve did not come up")
        token = httpx.post(f"{url}/api/v1/auth/login", headers={"Authorization": f"Bearer {login}"}).json()["token"]
        yield proc, url, token
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        out.close()


def test_kill_9_during_a_recording_loses_no_saved_episode(tmp_path: Path) -> None:
    (tmp_path / "rig.toml").write_text(TEST_RIG_TOML)
    with farm_serve(tmp_path) as (proc, url, token):
        c = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
        sess = c.post("/api/v1/sessions", json={"name": "crash", "task": "grape"}).json()
        saved = []
        for _ in range(2):
            ep = c.post("/api/v1/episodes", json={"session_id": sess["id"], "operator": "alice"}).json()
            time.sleep(1.0)
            saved.append(c.post(f"/api/v1/episodes/{ep['id']}/save").json())
            assert saved[-1]["status"] == "saved"
        c.put(f"/api/v1/episodes/{saved[0]['id']}/label", json={"success": True})
        doomed = c.post("/api/v1/episodes", json={"session_id": sess["id"], "operator": "alice"}).json()
        time.sleep(1.5)  # some flushes happen
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        c.close()

    db = sqlite3.connect(tmp_path / "farm.db")
    assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    db.close()

    with farm_serve(tmp_path) as (_proc, url, token):
        c = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
        assert c.get("/api/v1/rig").json()["state"] == "idle"
        eps = {e["id"]: e for e in c.get("/api/v1/episodes", params={"session_id": sess["id"]}).json()}
        for before in saved:
            after = eps[before["id"]]
            assert after["status"] == "saved"
            assert after["stream_stats"] == before["stream_stats"]
            r = c.get(f"/api/v1/episodes/{before['id']}/mcap")
            assert r.status_code == 200 and r.content.startswith(b"\x89MCAP0\r\n")
        assert eps[saved[0]["id"]]["success"] is True
        lost = eps[doomed["id"]]
        assert lost["status"] == "incomplete"
        assert "interrupted" in lost["notes"]
        assert lost["stream_stats"]["streams"]["tactile"]["count"] > 0  # readable up to its last flush
        from farm_core.recording import read_episode, read_meta

        assert read_meta(Path(lost["path"])).status == "incomplete"
        data = read_episode(Path(lost["path"]))
        assert data is not None
        # recording goes on normally after the restart
        ep = c.post("/api/v1/episodes", json={"session_id": sess["id"], "operator": "alice"}).json()
        time.sleep(0.5)
        assert c.post(f"/api/v1/episodes/{ep['id']}/save").json()["status"] == "saved"
        c.close()
