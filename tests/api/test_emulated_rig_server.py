"""``farm serve --rig`` on the emulated rig, over real HTTP: a hardware rig with every device connected, a
person's episode recorded from the emulated devices (FEATS force derived while recording, as a ``farm``
dataset needs), labelled, and the emulators gone when the server stops."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest

from farm_core.recording import channels as ch
from farm_core.recording.reader import read_episode
from farm_core.rig.emulated import FCI_PORT
from tests.api.conftest import free_port
from tests.emulated_rig import REPO, emulated_rig_file


@dataclass
class ServedLab:
    proc: subprocess.Popen[str]
    api: httpx.Client
    data_dir: Path


def _login(url: str, proc: subprocess.Popen[str], deadline: float) -> str:
    """The API token the printed one-time login URL is exchanged for (as a browser would)."""
    assert proc.stdout is not None
    line = ""
    while "token=" not in line:
        line = proc.stdout.readline()
        if not line or time.monotonic() > deadline:
            pytest.fail(f"farm serve printed no login URL (exit {proc.poll()})")
    secret = re.search(r"token=(\S+)", line)
    assert secret is not None
    while time.monotonic() < deadline:
        try:
            r = httpx.get(f"{url}/?token={secret.group(1)}", follow_redirects=False, timeout=10)
        except httpx.TransportError:
            time.sleep(0.5)
            continue
        token = r.cookies.get("farm_token")
        assert r.status_code == 303 and token, r.text
        return str(token)
    pytest.fail("farm serve did not answer")


@pytest.fixture(scope="module")
def served(emulated_source_episode: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServedLab]:
    root = tmp_path_factory.mktemp("emulated-serve")
    rig = emulated_rig_file(root, emulated_source_episode, max_playback_s=10.0)  # the whole source episode
    port = free_port()
    argv = [sys.executable, "-m", "app.cli.main", "serve", "--rig", str(rig), "--port", str(port)]
    argv += ["--viser-port", str(free_port()), "--data-dir", str(root / "data")]
    env = dict(
        os.environ,
        MUJOCO_GL="egl",
        FARM_DATABASE_URL=f"sqlite:///{root / 'farm.db'}",
        FARM_PRELOAD_POLICY_STACK="false",
        FARM_DASHBOARD_DIR=str(root / "no-dashboard"),
        FARM_SHIPPED_DIR=str(root / "no-shipped"),
    )
    with (root / "serve.log").open("w") as log:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log, text=True, env=env, cwd=REPO)
        try:
            token = _login(f"http://127.0.0.1:{port}", proc, time.monotonic() + 600)
            headers = {"Authorization": f"Bearer {token}"}
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=headers, timeout=60) as api:
                yield ServedLab(proc, api, root / "data")
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def test_the_rig_is_hardware_with_every_device_connected_and_streaming(served: ServedLab) -> None:
    body = served.api.get("/api/v1/rig").json()
    assert body["state"] == "idle", body
    assert body["kind"] == "hardware" and body["is_sim"] is False and body["rig_name"] == "emulated"
    assert set(body["devices"]) == {"camera", "tactile", "pose", "gripper", "arm"}
    assert all(d["connected"] and d["error"] is None for d in body["devices"].values()), body["devices"]
    time.sleep(1.0)
    later = served.api.get("/api/v1/rig").json()["devices"]
    assert all(later[k]["samples"] > d["samples"] for k, d in body["devices"].items()), (body["devices"], later)


def test_a_persons_episode_records_every_emulated_device_with_its_force(served: ServedLab) -> None:
    api = served.api
    session = api.post("/api/v1/sessions", json={"name": "emulated demos", "task": "grape", "operator": "alice"})
    assert session.status_code == 201, session.text
    ep = api.post("/api/v1/episodes", json={"session_id": session.json()["id"], "operator": "alice"})
    assert ep.status_code == 201, ep.text
    time.sleep(6.0)  # longer than the played episode: its playback loops
    saved = api.post(f"/api/v1/episodes/{ep.json()['id']}/save")
    assert saved.status_code == 200, saved.text
    assert saved.json()["status"] == "saved" and saved.json()["path"]
    data = read_episode(saved.json()["path"])
    topics = (ch.TOPIC_CAMERA, ch.TOPIC_TACTILE, ch.TOPIC_POSE, ch.TOPIC_GRIPPER, ch.TOPIC_ARM_POSE, ch.TOPIC_FORCE)
    for topic in topics:
        assert data.has(topic), (topic, sorted(data.streams))
    assert data.meta is not None and data.meta.derived["force"]["estimator"] == "FEATS"
    camera = data.stream(ch.TOPIC_CAMERA)
    assert camera.image(0).shape == (120, 212, 3)
    # it streamed throughout (the playback's rate is test_episode_playback's: a loaded server records less)
    assert (camera.t_ns[-1] - camera.t_ns[0]) * 1e-9 > 5.0 and np.all(np.diff(camera.t_ns) < 1e9)
    gripper = data.stream(ch.TOPIC_GRIPPER)
    assert np.all(gripper.fields["present_position_ticks"] == 700)  # nobody moved the emulated motor
    assert data.stream(ch.TOPIC_ARM_POSE).fields["position_m"].shape[1] == 3
    labelled = api.patch(f"/api/v1/episodes/{ep.json()['id']}", json={"success": True})
    assert labelled.status_code == 200, labelled.text


def test_stopping_the_server_stops_its_emulators(served: ServedLab) -> None:
    logs = served.data_dir / "emulated" / "logs"
    host = re.search(r"using '([0-9.]+)'", (logs / "franky_sim.log").read_text())
    assert host is not None
    ready = next(json.loads(line) for line in (logs / "bus_host.log").read_text().splitlines() if '"ready"' in line)
    assert Path(ready["gripper_port"]).exists()
    served.proc.send_signal(signal.SIGINT)
    assert served.proc.wait(timeout=120) == 0
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host.group(1), FCI_PORT))  # franky-sim let go of its FCI port
    assert not Path(ready["gripper_port"]).exists()
