"""Deployment runs on the emulated hardware rig, over real HTTP against ``farm serve --rig``: the shipped
grape policy rolls out through franky (franky-sim), the DYNAMIXEL driver (the XL430 emulator), the
RealSense and GelSight drivers (the episode's playback), paced by the operator's calls; each rollout is an
episode on disk. Faults are typed on the server's standard input, as a person would pull a cable:
``stall tactile`` and ``unplug gripper`` end the rollout with their reason; the e-stop reaches the
emulated motor and the arm."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from farm_core.recording import channels as ch
from farm_core.recording.reader import read_episode
from tests.api.conftest import free_port
from tests.api.test_emulated_rig_server import _login
from tests.emulated_rig import REPO, emulated_rig_file

#: recording the played episode and starting the emulators take minutes on a loaded test machine
pytestmark = pytest.mark.timeout(1800)

#: seconds a rollout may last in these tests (the operator or a fault usually ends it sooner)
ROLLOUT_S = 4.0
#: the stale-sensor limit of these tests' rig (s): the rig file's 0.2 s, loosened for a loaded test machine
SENSOR_AGE_S = 0.6


@dataclass
class Lab:
    proc: subprocess.Popen[str]
    api: httpx.Client

    def emulator(self, line: str) -> dict[str, Any]:
        """Type ``line`` on the server's standard input; the emulators' JSON answer."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        while True:
            out = self.proc.stdout.readline()
            assert out, f"farm serve ended (exit {self.proc.poll()})"
            if out.startswith('{"emulator"'):
                answer: dict[str, Any] = json.loads(out)
                assert answer["ok"], answer
                return answer

    def operator(self, run_id: int) -> dict[str, Any]:
        r = self.api.get(f"/api/v1/deployment-runs/{run_id}/operator")
        assert r.status_code == 200, r.text
        body: dict[str, Any] = r.json()
        return body

    def wait_phase(self, run_id: int, phase: str, index: int, timeout_s: float = 600.0) -> None:
        deadline = time.monotonic() + timeout_s
        status: dict[str, Any] = {}
        while time.monotonic() < deadline:
            status = self.operator(run_id)
            if status["phase"] == phase and status["index"] == index:
                return
            run = self.api.get(f"/api/v1/deployment-runs/{run_id}").json()
            assert run["status"] in ("created", "running"), (run, status)
            time.sleep(0.1)
        pytest.fail(f"run {run_id} never reached {phase} of rollout {index}: {status}")

    def rollouts(self, run_id: int, n: int, timeout_s: float = 120.0) -> list[dict[str, Any]]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            rows: list[dict[str, Any]] = self.api.get(f"/api/v1/deployment-runs/{run_id}/rollouts").json()
            if len(rows) >= n:
                return rows
            time.sleep(0.2)
        pytest.fail(f"run {run_id} reported fewer than {n} rollouts")

    def wait_run(self, run_id: int, status: str, timeout_s: float = 120.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        run: dict[str, Any] = {}
        while time.monotonic() < deadline:
            run = self.api.get(f"/api/v1/deployment-runs/{run_id}").json()
            if run["status"] == status:
                return run
            time.sleep(0.2)
        pytest.fail(f"run {run_id} is {run.get('status')}, not {status}: {run}")

    def start_run(self, n_rollouts: int, max_duration_s: float = ROLLOUT_S) -> int:
        checkpoints = self.api.get("/api/v1/checkpoints").json()
        grape = next(c for c in checkpoints if c["path"] == "shipped:farm-grape")
        body = {"name": "emulated", "task": "grape", "policy": "checkpoint", "checkpoint_id": grape["id"]}
        body.update(n_rollouts=n_rollouts, max_duration_s=max_duration_s)
        run = self.api.post("/api/v1/deployment-runs", json=body)
        assert run.status_code == 201, run.text
        started = self.api.post(f"/api/v1/deployment-runs/{run.json()['id']}/start")
        assert started.status_code == 200, started.text
        return int(run.json()["id"])

    def roll(self, run_id: int, index: int) -> None:
        """Wait for the scene-reset prompt of rollout ``index``, answer it, wait until the policy runs."""
        self.wait_phase(run_id, "waiting_for_scene", index)
        ready = self.api.post(f"/api/v1/deployment-runs/{run_id}/scene-ready")
        assert ready.status_code == 200, ready.text
        self.wait_phase(run_id, "rolling_out", index, timeout_s=60.0)


@pytest.fixture(scope="module")
def lab(emulated_source_episode: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    root = tmp_path_factory.mktemp("emulated-deploy")
    rig = emulated_rig_file(root, emulated_source_episode, max_playback_s=10.0)
    # the emulators get the CPU when the test machine gives it: on a loaded one a frame can arrive 200 ms late
    text = rig.read_text()
    assert "max_sensor_age_s = 0.2" in text
    rig.write_text(text.replace("max_sensor_age_s = 0.2", f"max_sensor_age_s = {SENSOR_AGE_S}"))
    port = free_port()
    argv = [sys.executable, "-m", "app.cli.main", "serve", "--rig", str(rig), "--port", str(port)]
    argv += ["--viser-port", str(free_port()), "--data-dir", str(root / "data")]
    env = dict(
        os.environ,
        MUJOCO_GL="egl",
        FARM_DATABASE_URL=f"sqlite:///{root / 'farm.db'}",
        FARM_PRELOAD_POLICY_STACK="false",
        FARM_DASHBOARD_DIR=str(root / "no-dashboard"),
    )
    with (root / "serve.log").open("w") as log:
        proc = subprocess.Popen(
            argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True, env=env, cwd=REPO
        )
        try:
            token = _login(f"http://127.0.0.1:{port}", proc, time.monotonic() + 600)
            headers = {"Authorization": f"Bearer {token}"}
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=headers, timeout=60) as api:
                yield Lab(proc, api)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def _episode(row: dict[str, Any]) -> Any:
    """The rollout's episode, read back from disk with every stream a demonstration has."""
    data = read_episode(row["path"])
    topics = (ch.TOPIC_CAMERA, ch.TOPIC_TACTILE, ch.TOPIC_FORCE, ch.TOPIC_GRIPPER, ch.TOPIC_ARM_POSE)
    for topic in (*topics, ch.TARGET_PREFIX + "policy"):
        assert data.has(topic), (topic, sorted(data.streams))
    return data


def test_two_rollouts_labelled_by_the_operator_give_the_runs_metrics(lab: Lab) -> None:
    run_id = lab.start_run(n_rollouts=2)
    lab.roll(run_id, 0)
    time.sleep(2.0)
    ended = lab.api.post(f"/api/v1/deployment-runs/{run_id}/end-rollout")  # the operator's stop
    assert ended.status_code == 200, ended.text
    lab.roll(run_id, 1)  # this one runs into the run's time limit
    lab.wait_run(run_id, "completed", timeout_s=60.0)
    first, second = lab.rollouts(run_id, 2)
    assert first["failure"] is None and second["failure"] == "timeout", (first, second)
    assert first["outcome"] is None and second["outcome"] is None  # a real rig has no success detector
    assert 1.0 < first["duration_s"] < ROLLOUT_S and second["duration_s"] == pytest.approx(ROLLOUT_S, abs=0.5)
    for row in (first, second):
        data = _episode(row)
        assert data.meta is not None and data.meta.status == "complete" and data.meta.operator == "policy"
        targets = data.stream(ch.TARGET_PREFIX + "policy").fields
        assert len(targets["sent_position_m"]) >= 5  # the policy ticked and the arm was sent its poses
        sent = np.asarray(targets["sent_position_m"])
        assert np.all(sent >= np.array([0.2, -0.5, 0.05]) - 1e-9) and np.all(sent <= np.array([0.8, 0.5, 0.7]))
        assert len(row["force_trace"]) > 10  # the gripper loop stepped on FEATS force
    ok = lab.api.put(f"/api/v1/rollouts/{first['id']}/label", json={"outcome": "success"})
    assert ok.status_code == 200, ok.text
    note = {"outcome": "failure", "failure": "slipped", "notes": "the grape slipped at the lift"}
    failed = lab.api.put(f"/api/v1/rollouts/{second['id']}/label", json=note)
    assert failed.status_code == 200 and failed.json()["failure"] == "slipped", failed.text
    m = lab.api.get(f"/api/v1/deployment-runs/{run_id}/metrics").json()
    assert (m["n_rollouts"], m["n_labelled"], m["n_success"]) == (2, 2, 1)
    assert m["success_rate"] == 0.5 and m["failures"] == {"slipped": 1}
    low, high = m["ci95"]
    assert low == pytest.approx(0.0945, abs=1e-3) and high == pytest.approx(0.9055, abs=1e-3)  # Wilson, n = 2


def test_the_estop_reaches_the_emulated_gripper_and_arm(lab: Lab) -> None:
    assert lab.emulator("register torque_enable")["value"] == 1
    run_id = lab.start_run(n_rollouts=2, max_duration_s=30.0)
    lab.roll(run_id, 0)
    time.sleep(2.0)
    r = lab.api.post("/api/v1/rig/estop", json={"reason": "test"})
    answered_ns = time.monotonic_ns()
    try:
        assert r.status_code == 200, r.text
        assert lab.emulator("register torque_enable")["value"] == 0  # the motor itself: torque off
        lab.wait_run(run_id, "stopped")
        (row,) = lab.rollouts(run_id, 1)
        assert row["failure"] == "estop", row
        data = _episode(row)
        targets = data.stream(ch.TARGET_PREFIX + "policy")
        assert targets.t_ns[-1] < answered_ns  # no target went to the arm after the e-stop answered
        arm = data.stream(ch.TOPIC_ARM_POSE)
        resting = arm.fields["position_m"][arm.t_ns > answered_ns + 100_000_000]
        assert len(resting) and np.ptp(resting, axis=0).max() < 0.005, resting  # the arm stopped
    finally:  # the rig the next tests share is reset whatever failed above
        assert lab.api.post("/api/v1/rig/reset").status_code == 200
        assert lab.emulator("register torque_enable")["value"] == 1


def test_a_stalled_tactile_sensor_and_an_unplugged_gripper_end_the_rollout(lab: Lab) -> None:
    run_id = lab.start_run(n_rollouts=3, max_duration_s=30.0)
    lab.roll(run_id, 0)
    time.sleep(1.5)
    lab.emulator("stall tactile")
    stalled = lab.rollouts(run_id, 1)[0]
    lab.emulator("resume tactile")
    assert stalled["failure"] == "stale_tactile", stalled
    data = _episode(stalled)
    assert data.meta is not None and "stopped delivering" in data.meta.notes["ended"], data.meta.notes
    lab.roll(run_id, 1)  # the arm went back to the start pose; the next rollout starts
    time.sleep(1.5)
    lab.emulator("unplug gripper")
    unplugged = lab.rollouts(run_id, 2)[1]
    assert unplugged["failure"] == "gripper_fault", unplugged
    data = _episode(unplugged)
    assert data.meta is not None and data.meta.notes["failure"] == "gripper_fault"
    status = lab.api.get("/api/v1/rig").json()
    assert status["devices"]["gripper"]["error"], status["devices"]["gripper"]
    lab.wait_phase(run_id, "waiting_for_scene", 2)
    assert lab.api.post(f"/api/v1/deployment-runs/{run_id}/stop").status_code == 200
    lab.wait_run(run_id, "stopped")
    assert len(lab.rollouts(run_id, 2)) == 2  # the rollout that never began is not reported
