"""api: 50 concurrent clients reading status and lists while a recording runs on the simulated rig.

A real ``farm serve`` process (simulated rig in real time, SQLite) is started; this process is the
client side: ``--clients`` concurrent HTTP clients (asyncio, httpx) each read the rig status and the
episode, session and job lists in turn for ``--seconds``, pausing ``--think-ms`` between requests (default:
the dashboard's rig polling period, so each client loads the server as one open dashboard does; the
clients start at staggered phases, as independent users do). ``--think-ms 0`` measures saturation
instead: then the latency is the queue in front of a server running at its capacity (``requests_per_s``).
Reports latency percentiles, errors, and the recorder's dropped frames per stream of the episode recorded
meanwhile.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil

from app.cli.output import progress

#: what each client reads, in turn
PATHS = ("/api/v1/rig", "/api/v1/episodes", "/api/v1/sessions", "/api/v1/jobs?kind=train")
#: the dashboard polls the rig status this often (frontend/src/App.tsx)
DASHBOARD_POLL_MS = 500.0
RIG_TOML = """
name = "sim-bench"
kind = "sim"

[sim]
realtime = true
camera_width = {w}
camera_height = {h}
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument(
        "--think-ms",
        type=float,
        default=DASHBOARD_POLL_MS,
        help="pause between a client's requests (default: the dashboard's rig polling period)",
    )
    parser.add_argument("--camera-width", type=int, default=848)
    parser.add_argument("--camera-height", type=int, default=480)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _clients(url: str, token: str, n: int, seconds: float, think_s: float) -> tuple[list[float], int]:
    latencies: list[float] = []
    errors = 0
    end = time.monotonic() + seconds
    limits = httpx.Limits(max_connections=n, max_keepalive_connections=n)
    async with httpx.AsyncClient(
        base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=30.0, limits=limits
    ) as client:

        async def one(i: int) -> None:
            nonlocal errors
            k = i
            # independent clients: each starts at its own phase of the polling period
            await asyncio.sleep(think_s * i / n)
            while time.monotonic() < end:
                t = time.perf_counter()
                try:
                    r = await client.get(PATHS[k % len(PATHS)])
                    ok = r.status_code == 200
                except httpx.HTTPError:
                    ok = False
                latencies.append(time.perf_counter() - t)
                errors += 0 if ok else 1
                k += 1
                await asyncio.sleep(think_s)

        await asyncio.gather(*(one(i) for i in range(n)))
    return latencies, errors


def run(args: argparse.Namespace) -> dict[str, Any]:
    root = Path(tempfile.mkdtemp(prefix="farm-bench-api-"))
    (root / "rig.toml").write_text(RIG_TOML.format(w=args.camera_width, h=args.camera_height))
    port = _free_port()
    env = {
        **os.environ,
        "FARM_DATA_DIR": str(root / "data"),
        "FARM_DATABASE_URL": f"sqlite:///{root / 'farm.db'}",
        "MUJOCO_GL": "egl",
    }
    farm = shutil.which("farm", path=str(Path(sys.executable).parent)) or "farm"
    cmd = [farm, "serve", "--rig", str(root / "rig.toml"), "--port", str(port), "--viser-port", str(_free_port())]
    log = (root / "server.log").open("w")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True, env=env, cwd=root)
    try:
        assert proc.stdout is not None
        login = None
        deadline = time.monotonic() + 180
        while login is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                raise RuntimeError(f"farm serve exited: {(root / 'server.log').read_text()[-2000:]}")
            m = re.search(r"\?token=(\S+)", line)
            login = m.group(1) if m else None
        if login is None:
            raise RuntimeError("farm serve printed no login URL")
        url = f"http://127.0.0.1:{port}"
        while True:
            try:
                if httpx.get(f"{url}/api/v1/health", timeout=2).json().get("rig_state") == "idle":
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("the server's rig did not become idle")
            time.sleep(0.5)
        token = httpx.post(f"{url}/api/v1/auth/login", headers={"Authorization": f"Bearer {login}"}).json()["token"]
        api = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
        session = api.post("/api/v1/sessions", json={"name": "bench", "task": "grape"}).json()
        episode = api.post("/api/v1/episodes", json={"session_id": session["id"], "operator": "bench"}).json()
        progress(f"recording episode {episode['id']}; {args.clients} clients reading for {args.seconds:.0f} s")
        server_ps = psutil.Process(proc.pid)
        c0 = server_ps.cpu_times()
        lat, errors = asyncio.run(_clients(url, token, args.clients, args.seconds, args.think_ms / 1000.0))
        c1 = server_ps.cpu_times()
        saved = api.post(f"/api/v1/episodes/{episode['id']}/save").json()
        streams = saved.get("stream_stats", {}).get("streams", {})
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
    ms = np.asarray(lat) * 1000.0
    dropped = {k: int(v.get("dropped_frames", 0)) for k, v in streams.items()}
    return {
        "bench": "api",
        "clients": args.clients,
        "seconds": args.seconds,
        "think_ms": args.think_ms,
        "requests": len(lat),
        "requests_per_s": len(lat) / args.seconds,
        "errors": errors,
        "p50_ms": float(np.percentile(ms, 50)) if len(ms) else None,
        "p99_ms": float(np.percentile(ms, 99)) if len(ms) else None,
        "server_cpu_cores": (c1.user + c1.system - c0.user - c0.system) / args.seconds,
        "dropped_frames": dropped,
        "targets": {
            "p99_ms<=50": bool(len(ms) and np.percentile(ms, 99) <= 50.0),
            "no_dropped_frames": bool(streams) and not any(dropped.values()),
        },
        "machine": f"{psutil.cpu_count()} CPU, {round(psutil.virtual_memory().total / 2**30)} GiB",
    }
