"""The live view on the simulated rig, seen through viser's wire protocol by a websocket client (as a
browser sees it): all five image streams arrive, nothing is streamed without a client, and a person
records a demonstration by hand (checkbox, gizmo and width slider messages drive the simulated gripper
while the lab runtime records a person's episode)."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from app.bench.viser_client import ViserClient, image_arrivals
from app.live import LiveView, LiveViewConfig, RigOnlyRuntime
from app.live.poses import T_to_wxyz_pos
from app.live.streams import IMAGE_STREAMS
from app.services.activities import RecordingRequest
from app.services.rig_runtime import EpisodeEnd, RigRuntime
from farm_core.recording import read_episode
from farm_core.rig import Rig, RigConfig, build_rig
from sim.rig import sim_world

#: a small wrist camera spares the (shared) CPU; the live view does not care about the size
SIM = {"realtime": True, "camera_width": 160, "camera_height": 90}


def _rig() -> Rig:
    return build_rig(RigConfig(name="sim", kind="sim", sim=dict(SIM)))


def _wait(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _config(tmp_path: Path, resend_unchanged: bool = False, thread_nice: int = 0) -> LiveViewConfig:
    # FEATS weights that do not exist: the view must fall back to the ground truth and say so
    return LiveViewConfig(
        port=0,
        feats_weights=tmp_path / "not-trained.safetensors",
        idle_poll_s=0.1,
        resend_unchanged=resend_unchanged,
        thread_nice=thread_nice,
    )


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    r = _rig()
    r.connect()
    try:
        yield r
    finally:
        r.disconnect()


@pytest.mark.parametrize("resend_unchanged", [True, False])
def test_five_image_streams_reach_a_websocket_client(rig: Rig, tmp_path: Path, resend_unchanged: bool) -> None:
    # with resending, the view's threads also yield to the rig's (LiveViewConfig.thread_nice)
    view = LiveView(RigOnlyRuntime(rig), _config(tmp_path, resend_unchanged, thread_nice=3 if resend_unchanged else 0))
    try:
        arrivals, on_message = image_arrivals(view)
        client = ViserClient(f"ws://127.0.0.1:{view.port}", on_message).start()
        try:
            _wait(lambda: view.n_clients() == 1, 20, "viser to count the client")
            assert rig.arm is not None
            T0 = rig.arm.current_pose()
            t0 = time.monotonic()

            def moving_and_all_arrived() -> bool:
                T = T0.copy()  # move the arm so that the wrist camera sees something new
                T[1, 3] += 0.03 * np.sin(2.0 * (time.monotonic() - t0))
                assert rig.arm is not None
                rig.arm.send_target(T)
                return all(arrivals[k] for k in IMAGE_STREAMS) and len(arrivals["wrist"]) >= 3

            _wait(moving_and_all_arrived, 60, "updates of every image stream")
            if resend_unchanged:  # every tactile sample updates the force images, though they stay the same
                # (the view's first client also receives the blank image each panel starts with)
                _wait(lambda: all(len(arrivals[k]) >= 6 for k in ("shear_x", "normal_z")), 30, "force updates")
            assert rig.arm is not None
            rig.arm.send_target(T0)
        finally:
            client.close()
        # the view counts an update just after queueing it, so the client may have it a moment earlier
        _wait(lambda: all(view.stats[k].sent >= 1 for k in IMAGE_STREAMS), 5, "the view to count its updates")
        # the view's threads run at the configured nice increment below the thread that made the view
        own = {t.name: t.native_id for t in threading.enumerate() if t.name in ("live-images", "live-force")}
        assert len(own) == 2
        base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        for name, tid in own.items():
            assert tid is not None and os.getpriority(os.PRIO_PROCESS, tid) == base + view.config.thread_nice, name
        # nothing touches the pad: every force grid after the first is zero again; sent again, or recorded
        # as unchanged when only changes are sent
        force_streams = ("shear_x", "shear_y", "normal_z")
        if resend_unchanged:
            assert not any(view.stats[k].unchanged for k in force_streams)
            _wait(lambda: all(view.stats[k].sent >= 5 for k in force_streams), 5, "the view to count the force updates")
        else:
            assert all(view.stats[k].unchanged for k in force_streams)
        assert view.force_source.kind == "ground truth"
        assert "no FEATS weights" in view.force_source.detail
        # without a browser the view sends nothing
        _wait(lambda: view.n_clients() == 0, 20, "viser to notice the client left")
        time.sleep(0.5)
        sent = {k: view.stats[k].sent for k in IMAGE_STREAMS}
        time.sleep(1.5)
        assert {k: view.stats[k].sent for k in IMAGE_STREAMS} == sent
    finally:
        view.close()


def test_default_weights_path_is_the_estimators() -> None:
    from app.live.force_worker import default_feats_weights
    from farm_core.force.estimator import SIM_WEIGHTS

    assert default_feats_weights() == SIM_WEIGHTS


def test_recording_by_hand_in_simulation(tmp_path: Path) -> None:
    runtime = RigRuntime(_rig)
    runtime.start()
    assert str(runtime.state) == "idle", runtime.snapshot().message
    view = LiveView(runtime, _config(tmp_path))
    ends: list[EpisodeEnd] = []
    client = ViserClient(f"ws://127.0.0.1:{view.port}", lambda _m, _t: None).start()
    try:
        _wait(lambda: view.n_clients() == 1, 20, "viser to count the client")
        rig = runtime.rig
        assert rig is not None and rig.arm is not None and rig.gripper is not None
        world = sim_world(rig)
        ids = view.control_ids()
        folder = tmp_path / "episodes" / "000001"
        runtime.start_recording(
            RecordingRequest(episode_id=1, episode_dir=folder, task="grape", operator="human"), ends.append
        )
        assert str(runtime.state) == "recording"

        # the person switches hand control on, drags the gizmo 4 cm forward and 3 cm down, closes to 30 mm
        client.send("GuiUpdateMessage", uuid=ids["hand"], updates={"value": True})
        _wait(lambda: view.hand_control, 10, "hand control to switch on")
        T0 = rig.arm.current_pose()
        gap0 = world.finger_gap_m()
        T1 = T0.copy()
        T1[:3, 3] += (0.04, 0.0, -0.03)
        wxyz, pos = T_to_wxyz_pos(T1)
        client.send(
            "TransformControlsUpdateMessage",
            name=ids["gizmo"],
            wxyz=tuple(float(v) for v in wxyz),
            position=tuple(float(v) for v in pos),
            owner="",
        )
        client.send("GuiUpdateMessage", uuid=ids["width_mm"], updates={"value": 30.0})
        try:
            _wait(lambda: float(np.linalg.norm(world.ee_pose()[:3, 3] - T1[:3, 3])) < 0.005, 60, "the gizmo pose")
        except AssertionError as err:
            raise AssertionError(
                f"{err}: gripper at {world.ee_pose()[:3, 3]}, target {world.ee_target()[:3, 3]}, gizmo at "
                f"{T1[:3, 3]}; view: {view.hand.message!r}; arm error {rig.arm.error}"
            ) from err
        _wait(lambda: abs(world.finger_gap_m() - 0.030) < 0.003, 60, "the fingers to close to 30 mm")
        # the nudge buttons move the target by one step (the keyboard-free way to make small moves)
        z_before = float(world.ee_target()[2, 3])
        client.send("GuiUpdateMessage", uuid=ids["nudge"], updates={"value": "z+"})
        step = view.config.nudge_step_m
        _wait(lambda: abs(float(world.ee_target()[2, 3]) - (z_before + step)) < 1e-6, 10, "the z+ nudge")
        assert gap0 > 0.05
        time.sleep(0.3)  # a few more samples at the new pose
        end = runtime.finish_recording("save")
    finally:
        client.close()
        view.close()
        runtime.close()
    assert end.status == "saved" and ends and ends[0].status == "saved"
    assert end.files.path is not None
    ep = read_episode(end.files.path)
    assert ep.meta is not None and ep.meta.operator == "human"
    pose = ep.stream("/pose")
    p = pose.fields["position_m"]
    assert p[0, 0] < T0[0, 3] + 0.01 and p[-1, 0] > T0[0, 3] + 0.035, "the recorded pose follows the gizmo"
    assert p[-1, 2] < T0[2, 3] - 0.02
    gripper = ep.stream("/gripper/state")
    width = gripper.fields["width_m"]
    assert width[0] > 0.05 and abs(float(width[-1]) - 0.030) < 0.004, "the recorded width follows the slider"


def test_hand_control_refuses_without_a_person_or_after_estop(tmp_path: Path) -> None:
    runtime = RigRuntime(_rig)
    runtime.start()
    view = LiveView(runtime, _config(tmp_path))
    client = ViserClient(f"ws://127.0.0.1:{view.port}", lambda _m, _t: None).start()
    try:
        _wait(lambda: view.n_clients() == 1, 20, "viser to count the client")
        ids = view.control_ids()
        client.send("GuiUpdateMessage", uuid=ids["hand"], updates={"value": True})
        _wait(lambda: view.hand_control, 10, "hand control to switch on")
        runtime.estop("test")
        _wait(lambda: not view.hand_control, 10, "the e-stop to switch hand control off")
        rig = runtime.rig
        assert rig is not None
        world = sim_world(rig)
        target0 = world.ee_target()
        T1 = target0.copy()
        T1[0, 3] += 0.05
        wxyz, pos = T_to_wxyz_pos(T1)
        client.send(
            "TransformControlsUpdateMessage",
            name=ids["gizmo"],
            wxyz=tuple(float(v) for v in wxyz),
            position=tuple(float(v) for v in pos),
            owner="",
        )
        client.send("GuiUpdateMessage", uuid=ids["hand"], updates={"value": True})
        time.sleep(1.0)
        assert not view.hand_control
        assert np.allclose(world.ee_target(), target0)
    finally:
        client.close()
        view.close()
        runtime.close()


def test_hand_control_ends_when_the_gripper_fails_and_the_images_keep_flowing(tmp_path: Path) -> None:
    """A gripper that stops answering (unplugged) refuses the hand controller's command: hand control
    switches off and says why, and the tactile and force images go on at the sensor's rate."""
    runtime = RigRuntime(_rig)
    runtime.start()
    view = LiveView(runtime, _config(tmp_path, resend_unchanged=True))
    arrivals, on_message = image_arrivals(view)
    client = ViserClient(f"ws://127.0.0.1:{view.port}", on_message).start()
    try:
        _wait(lambda: view.n_clients() == 1, 20, "viser to count the client")
        client.send("GuiUpdateMessage", uuid=view.control_ids()["hand"], updates={"value": True})
        _wait(lambda: view.hand_control, 10, "hand control to switch on")
        rig = runtime.rig
        assert rig is not None and rig.gripper is not None
        rig.gripper.disconnect()
        _wait(lambda: not view.hand_control, 10, "the refused command to switch hand control off")
        assert view.hand.message.startswith("hand control stopped:"), view.hand.message
        before = len(arrivals["normal_z"])
        time.sleep(2.0)
        after = len(arrivals["normal_z"])
    finally:
        client.close()
        view.close()
        runtime.close()
    # 25 Hz sensor: about 50 force images in 2 s (a failing step used to stall the force thread 1 s a frame)
    assert after - before >= 15, (before, after)


def test_feats_loads_in_the_background_while_images_keep_flowing(
    rig: Rig, tmp_path: Path, gelsight_fixtures: Path
) -> None:
    import torch

    from farm_core.force.estimator import save_checkpoint
    from farm_core.force.network import FeatsUNet
    from farm_core.force.normalization import load_normalization

    torch.manual_seed(0)
    norm = load_normalization(gelsight_fixtures / "normalization_08042025_122519.npy")
    weights = save_checkpoint(FeatsUNet(), norm, tmp_path / "feats.safetensors")  # untrained, the real format
    view = LiveView(RigOnlyRuntime(rig), LiveViewConfig(port=0, feats_weights=weights, idle_poll_s=0.1))
    try:
        arrivals, on_message = image_arrivals(view)
        client = ViserClient(f"ws://127.0.0.1:{view.port}", on_message).start()
        try:
            _wait(lambda: view.force_source.kind == "feats", 180, "the FEATS pipeline to load")
            during_load = {k: len(v) for k, v in arrivals.items()}
            _wait(lambda: len(arrivals["normal_z"]) > during_load["normal_z"], 60, "FEATS force images")
        finally:
            client.close()
    finally:
        view.close()
    # the tactile images kept coming while torch traced the network
    assert during_load["tactile"] >= 1 and during_load["normal_z"] >= 1
    assert "FEATS estimate" in view.force_source.detail


def test_the_server_setting_chooses_whether_unchanged_images_are_sent(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.config import Settings
    from app.live import attach

    assert Settings().live_resend_unchanged is True  # as a video stream: every sample's image
    monkeypatch.setenv("FARM_LIVE_RESEND_UNCHANGED", "false")
    view = attach(RigOnlyRuntime(None), Settings(viser_port=0))
    try:
        assert view.config.resend_unchanged is False and view.config.host == "127.0.0.1"
    finally:
        view.close()


def test_force_estimates_are_shown_in_capture_order_per_rig(monkeypatch: pytest.MonkeyPatch) -> None:
    """A worker that finishes an older frame after a newer one was shown is skipped; a rig of another
    activity has its own clock, so its frames are shown although their times are earlier."""
    from farm_core.devices.samples import TactileFrame

    view = LiveView(RigOnlyRuntime(None), LiveViewConfig(port=0, use_feats=False))
    shown: list[tuple[str, int]] = []
    monkeypatch.setattr(view.force, "show", lambda rig, frame, *rest: shown.append((rig, frame.t_ns)))
    try:
        lab, rollout = "lab rig", "rollout rig"
        for rig, t_ns in ((lab, 80), (lab, 40), (lab, 120), (rollout, 5), (rollout, 45), (lab, 200)):
            view.force.apply_in_order(rig, TactileFrame(t_ns=t_ns, image=None), None, None, "none")  # type: ignore[arg-type]
        assert shown == [(lab, 80), (lab, 120), (rollout, 5), (rollout, 45), (lab, 200)]
        assert view.feats_skipped == 1
    finally:
        view.close()


@pytest.mark.parametrize("resend_unchanged", [True, False])
def test_a_new_image_whose_encoding_equals_the_shown_one_counts_as_unchanged(resend_unchanged: bool) -> None:
    """A frame that differs from the last by a grey level the JPEG absorbs encodes to the same bytes, which
    viser would not send: the view sends it again when every sample is sent, and counts it as unchanged
    (the browser shows it already) when only changes are."""
    from farm_core.clock import MonotonicClock

    view = LiveView(RigOnlyRuntime(None), LiveViewConfig(port=0, use_feats=False, resend_unchanged=resend_unchanged))
    arrivals, on_message = image_arrivals(view)
    client = ViserClient(f"ws://127.0.0.1:{view.port}", on_message).start()
    try:
        _wait(lambda: view.n_clients() == 1, 10, "the client to connect")
        grey = np.full((48, 64, 3), 128, np.uint8)
        nudged = grey.copy()
        nudged[20, 30, 1] += 1
        clock = MonotonicClock()
        assert view.streams.push("wrist", grey, clock.now_ns(), clock)
        first = view.streams.handles["wrist"]._data

        # before the next sample, as a camera's period leaves (viser replaces an update not yet sent)
        def arrived() -> int:  # updates carrying those bytes (the panel's own first image differs)
            return sum(1 for _t, k in arrivals["wrist"] if k == hash(first))

        _wait(lambda: arrived() == 1, 10, "the first image")
        assert view.streams.push("wrist", nudged, clock.now_ns(), clock) is resend_unchanged
        # the precondition: the two frames' JPEGs are the same bytes
        assert view.streams.handles["wrist"]._data == first
        sends = view.stats["wrist"].sends
        if resend_unchanged:
            assert [s.key for s in sends] == [hash(first)] * 2
            _wait(lambda: arrived() == 2, 10, "both images")
        else:
            assert [s.key for s in sends] == [hash(first)] and len(view.stats["wrist"].unchanged) == 1
    finally:
        client.close()
        view.close()
