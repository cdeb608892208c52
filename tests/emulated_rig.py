"""What the emulated-rig tests share: a short recorded episode to play, and a copy of ``rigs/emulated.toml``
that plays it.

The episode is recorded by ``farm record`` on a small simulated rig (212x120 wrist camera), in a process
of its own, so the test process never renders; the scripted expert is cut after a few seconds.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EMULATED_RIG = REPO / "rigs" / "emulated.toml"

SMALL_SIM_RIG = """
name = "sim-small"
kind = "sim"
[sim]
camera_width = 212
camera_height = 120
"""


def record_source_episode(folder: Path, seconds: float = 2.0) -> Path:
    """Record one scripted grape episode of ``seconds`` (simulated) under ``folder``; returns its folder."""
    folder.mkdir(parents=True, exist_ok=True)
    rig = folder / "sim-small.toml"
    rig.write_text(SMALL_SIM_RIG)
    out = folder / "episodes"
    argv = [sys.executable, "-m", "app.cli.main", "record", "--rig", str(rig), "--task", "grape"]
    argv += ["--operator", "expert", "--max-seconds", str(seconds), "--keep-failed", "--no-force", "--no-width"]
    argv += ["--out", str(out), "--json"]
    env = dict(os.environ, MUJOCO_GL="egl", FARM_DATA_DIR=str(folder / "data"))
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=REPO, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    return out / str(summary["episodes"][0]["episode_id"])


def emulated_rig_file(folder: Path, episode: Path, max_playback_s: float = 2.0) -> Path:
    """``rigs/emulated.toml`` playing ``episode`` (its first ``max_playback_s`` s), written into ``folder``."""
    text = EMULATED_RIG.read_text()
    lines = []
    for line in text.splitlines():
        if line.startswith("# episode = "):
            line = f'episode = "{episode}"'
        elif line.startswith("max_playback_s = "):
            line = f"max_playback_s = {max_playback_s}"
        lines.append(line)
    assert f'episode = "{episode}"' in lines, "rigs/emulated.toml lost its '# episode = ' line"
    path = folder / "emulated.toml"
    path.write_text("\n".join(lines) + "\n")
    return path
