"""Crash safety of raw episodes: kill -9 mid-episode, and a full disk (RLIMIT_FSIZE in a subprocess)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

from farm_core.recording import channels as ch
from farm_core.recording import read_episode, read_meta, scan_episodes

REPO = Path(__file__).resolve().parents[2]

PRELUDE = textwrap.dedent(
    """
    import os, sys, json, time
    from farm_core.recording import Recorder, RecorderConfig
    from farm_core.rig import RigConfig, build_rig
    from sim.rig import sim_world
    root = sys.argv[1]
    rig = build_rig(RigConfig(name="sim-crash", kind="sim", sim={"camera_width": 212, "camera_height": 120}))
    rig.connect()
    world = sim_world(rig)
    rec = Recorder(rig, root, RecorderConfig(flush_interval_s=0.2{config}), mode="pump")
    world.add_post_step_hook(lambda w: rec.pump())
    def say(*parts):
        print(*parts, flush=True)
    """
)


def _prelude(config: str = "") -> str:
    """:data:`PRELUDE` with ``config`` (keyword arguments after a comma) added to its RecorderConfig."""
    return PRELUDE.replace("{config}", config)


class _Child:
    """A recording subprocess; its standard error goes to a file: a pipe that is only read at the end blocks
    the child once it fills."""

    def __init__(self, code: str, root: Path, limit_bytes: int | None = None) -> None:
        env = dict(os.environ, MUJOCO_GL="egl", PYTHONPATH=str(REPO))
        if limit_bytes is not None:
            code = (
                "import resource, signal\n"
                "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
                f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit_bytes}, {limit_bytes}))\n" + code
            )
        self.stderr_file = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115  # open while the child runs: end() closes it
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, str(root)],
            stdout=subprocess.PIPE,
            stderr=self.stderr_file,
            text=True,
            env=env,
        )

    def stderr(self) -> str:
        self.stderr_file.seek(0)
        return self.stderr_file.read()

    def wait_for(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                raise AssertionError(f"process ended before '{prefix}': {self.stderr()}")
            if line.startswith(prefix):
                return line.strip()
        raise AssertionError(f"no '{prefix}' within {timeout_s} s")

    def end(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.stderr_file.close()


def test_kill_9_mid_episode_keeps_saved_and_marks_interrupted(tmp_path: Path) -> None:
    code = _prelude() + textwrap.dedent(
        """
        rec.start(task="plant", operator="crash")
        world.step_for(0.5)
        meta = rec.save()
        say("SAVED", meta.episode_id)
        rec.start(task="plant", operator="crash")
        world.step_for(0.6)
        rec.flush()
        say("FLUSHED", rig.pose.read_latest(10).t_ns)
        while True:
            world.step_for(0.1)   # more, unflushed data until killed
            say("MORE")
        """
    )
    child = _Child(code, tmp_path)
    try:
        saved_id = child.wait_for("SAVED", 120).split()[1]
        flushed_t_ns = int(child.wait_for("FLUSHED", 60).split()[1])
        child.wait_for("MORE", 30)
        child.proc.send_signal(signal.SIGKILL)
        child.proc.wait(10)
    finally:
        child.end()
    assert child.proc.returncode == -signal.SIGKILL
    folders = sorted(p.name for p in tmp_path.iterdir())
    assert len(folders) == 2 and folders[0] == saved_id
    interrupted = tmp_path / folders[1]
    assert read_meta(interrupted).status == "recording"
    saved_bytes = (tmp_path / saved_id / "episode.mcap").read_bytes()

    metas = {m.episode_id: m for m in scan_episodes(tmp_path)}
    # the saved episode is untouched and complete
    assert metas[saved_id].status == "complete"
    assert (tmp_path / saved_id / "episode.mcap").read_bytes() == saved_bytes
    full = read_episode(tmp_path / saved_id)
    assert not full.truncated and len(full.stream(ch.TOPIC_TACTILE)) == metas[saved_id].streams["tactile"].count
    # the interrupted one is marked incomplete and reads up to (at least) its last flush
    m = metas[folders[1]]
    assert m.status == "incomplete" and m.error and read_meta(interrupted).status == "incomplete"
    part = read_episode(interrupted)
    assert part.truncated
    pose = part.stream(ch.TOPIC_POSE)
    assert pose.t_ns[-1] >= flushed_t_ns
    assert np.all(np.diff(pose.t_ns) > 0)
    assert len(part.stream(ch.TOPIC_TACTILE)) >= 14  # 0.6 s at 25 Hz flushed
    assert m.streams["pose"].count == len(pose) and m.streams["pose"].dropped_frames == 0
    assert m.duration_s >= 0.55  # the flushed 0.6 s, to within a sample period
    # a second scan changes nothing
    assert scan_episodes(tmp_path)[1].status == "incomplete"


def test_full_disk_fails_the_episode_and_keeps_the_rest(tmp_path: Path) -> None:
    # small chunks are written while messages are logged, between flushes: the SDK warns on each message
    # after the first failed write until the next flush finds the failure
    code = _prelude(", chunk_size_bytes=1 << 16") + textwrap.dedent(
        """
        rec.start(task="plant", operator="disk")
        world.step_for(0.3)
        say("SAVED", rec.save().episode_id)
        rec.start(task="plant", operator="disk")
        t0 = time.monotonic()
        while rec.error is None and time.monotonic() - t0 < 60:
            world.step_for(0.1)
        try:
            rec.save()
            say("RESULT", json.dumps({"raised": None}))
        except Exception as err:
            say("RESULT", json.dumps({"raised": type(err).__name__, "message": str(err)}))
        """
    )
    child = _Child(code, tmp_path, limit_bytes=1_000_000)
    try:
        saved_id = child.wait_for("SAVED", 120).split()[1]
        result = json.loads(child.wait_for("RESULT", 120).split(" ", 1)[1])
        child.proc.wait(30)
        stderr = child.stderr()
    finally:
        child.end()
    assert result["raised"] == "DataError" and "disk may be full" in result["message"]
    # the SDK's warning for each message written after the failure shows once (farm_core.recording.sink_warnings)
    sdk_warnings = [line for line in stderr.splitlines() if line.startswith("error logging message")]
    assert len(sdk_warnings) == len(set(sdk_warnings)), sdk_warnings[:5]
    metas = {m.episode_id: m for m in scan_episodes(tmp_path)}
    assert metas[saved_id].status == "complete"
    assert not read_episode(tmp_path / saved_id).truncated
    failed = [m for m in metas.values() if m.episode_id != saved_id]
    assert len(failed) == 1 and failed[0].status == "failed" and "disk may be full" in (failed[0].error or "")
    part = read_episode(tmp_path / failed[0].episode_id)
    assert len(part.stream(ch.TOPIC_TACTILE)) > 0
    assert (tmp_path / failed[0].episode_id / "episode.mcap").stat().st_size <= 1_000_000
