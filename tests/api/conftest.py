"""A real server over real HTTP: uvicorn on a free loopback port, in a thread, on the simulated rig."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import uvicorn

from app.config import Settings
from app.main import build_lab, create_app
from app.services.default_adapters import preload_server_stack
from app.services.lab import Lab
from app.services.tokens import create_token

# torch/diffusers must be loaded before anything in this process renders through Mesa's EGL (a deployment
# run loading them later, while or after the simulated rig rendered, can crash the process): collection
# imports this file before any test runs
preload_server_stack()

#: a light simulated rig for tests: real-time stepping, small camera frames
TEST_RIG_TOML = """
name = "sim-test"
kind = "sim"

[sim]
realtime = true
camera_width = 212
camera_height = 120
"""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class LiveServer:
    """A running server: ``url``, an api ``token``, and the in-process ``lab`` for white-box checks."""

    url: str
    token: str
    lab: Lab
    settings: Settings

    def client(self, token: str | None = "default", timeout: float = 30.0) -> httpx.Client:
        headers = {}
        tok = self.token if token == "default" else token
        if tok:
            headers["Authorization"] = f"Bearer {tok}"
        return httpx.Client(base_url=self.url, headers=headers, timeout=timeout)


def make_settings(
    root: Path, rig: str | None = None, preload_policy: bool = False, shipped_dir: Path | None = None
) -> Settings:
    """Settings of a test server under ``root``; no shipped policies unless ``shipped_dir`` names a folder."""
    rig_path = root / "rig.toml"
    rig_path.write_text(TEST_RIG_TOML)
    return Settings(
        database_url=f"sqlite:///{root / 'farm.db'}",
        data_dir=root / "data",
        rig=rig or str(rig_path),
        dashboard_dir=root / "no-dashboard",
        preload_policy_stack=preload_policy,
        shipped_dir=shipped_dir or root / "no-shipped",
    )


@contextmanager
def run_server(settings: Settings, live_view: bool = False) -> Iterator[LiveServer]:
    """Start the app on a free port in a thread; yields once it answers, stops it afterwards."""
    lab = build_lab(settings)
    app = create_app(settings, lab=lab, live_view=live_view)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, name="test-uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + 300  # a loaded shared machine can take minutes to import the policy stack
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the test server did not start")
        time.sleep(0.02)
    with lab.db.session() as s:
        token = create_token(s, "pytest")
    try:
        yield LiveServer(url=f"http://127.0.0.1:{port}", token=token, lab=lab, settings=settings)
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        lab.db.dispose()


@pytest.fixture(scope="module")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """One server per test module on the (real-time) simulated rig with a fresh SQLite database."""
    root = tmp_path_factory.mktemp("server")
    with run_server(make_settings(root)) as srv:
        yield srv


@pytest.fixture()
def api(live_server: LiveServer) -> Iterator[httpx.Client]:
    """An authorised client of the module's server."""
    with live_server.client() as c:
        yield c


@pytest.fixture()
def reset_rig(live_server: LiveServer) -> Iterator[None]:
    """Leave the rig idle after the test (end a recording, leave the e-stop)."""
    yield
    rt = live_server.lab.runtime
    snap = rt.snapshot()
    if snap.state == "recording":
        rt.finish_recording("discard")
    if rt.state == "rollout":
        rt.stop_rollouts()
    if rt.state == "estopped":
        deadline = time.monotonic() + 10
        while rt.snapshot().episode_id is not None and time.monotonic() < deadline:
            time.sleep(0.01)
        rt.reset()
