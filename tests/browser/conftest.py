"""A real ``farm serve`` process (simulated rig, SQLite, built dashboard) and Debian's headless Chromium."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = os.environ.get("FARM_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    # WebGL for the embedded viser view without a GPU: SwiftShader through ANGLE
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
LOGIN_RE = re.compile(r"(http://\S+/\?token=\S+)")
#: the simulated rig the browser tests drive: real time, a small wrist camera to spare the CPU
RIG_TOML = """
name = "sim-browser"
kind = "sim"

[sim]
realtime = true
camera_width = 212
camera_height = 120
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Served:
    url: str
    login_url: str
    viser_port: int
    log_path: Path


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """``farm serve`` as a user starts it, with its one-time login URL read from its standard output."""
    dist = REPO / "frontend" / "dist" / "index.html"
    if not dist.is_file():
        pytest.fail("the dashboard is not built: run `make frontend` (make test does)")
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Chromium not found at {CHROMIUM}: `make install` installs Debian's chromium")
    root = tmp_path_factory.mktemp("served")
    (root / "rig.toml").write_text(RIG_TOML)
    port, viser_port = _free_port(), _free_port()
    env = {
        **os.environ,
        "FARM_DATA_DIR": str(root / "data"),
        "FARM_DATABASE_URL": f"sqlite:///{root / 'farm.db'}",
        "FARM_DASHBOARD_DIR": str(dist.parent),
        # Chromium with software WebGL on 2 cores, the view embedded: decode only the images that change
        "FARM_LIVE_RESEND_UNCHANGED": "false",
        "MUJOCO_GL": "egl",
    }
    farm = shutil.which("farm", path=str(Path(sys.executable).parent)) or "farm"
    log_path = root / "server.log"
    log = log_path.open("w")
    proc = subprocess.Popen(
        [farm, "serve", "--rig", str(root / "rig.toml"), "--port", str(port), "--viser-port", str(viser_port)],
        stdout=subprocess.PIPE,
        stderr=log,
        text=True,
        env=env,
        cwd=root,
    )
    try:
        assert proc.stdout is not None
        login_url = None
        deadline = time.monotonic() + 120
        while login_url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                if proc.poll() is not None:
                    pytest.fail(f"farm serve exited with {proc.returncode}: {log_path.read_text()[-3000:]}")
                continue
            m = LOGIN_RE.search(line)
            if m:
                login_url = m.group(1)
        if login_url is None:
            pytest.fail("farm serve printed no login URL")
        url = f"http://127.0.0.1:{port}"
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{url}/api/v1/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.5)
        yield Served(url, login_url, viser_port, log_path)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
