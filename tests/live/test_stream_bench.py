"""`farm bench stream` end to end, briefly: an expert demonstrates in simulation, one websocket client
counts what the live view delivers."""

from __future__ import annotations

import argparse
import os

import pytest

from app.bench import stream as stream_bench
from app.bench import viser_client
from app.bench.expert_demo import ExpertDemo
from app.live.streams import IMAGE_STREAMS
from farm_core.errors import CommunicationError, DeviceError
from farm_core.force.estimator import FEATS_DEVICE_ENV, feats_device


def _args(**overrides: object) -> argparse.Namespace:
    """The bench's own command-line defaults, shortened and with a small camera, then ``overrides``."""
    parser = argparse.ArgumentParser()
    stream_bench.add_arguments(parser)
    args = parser.parse_args([])
    short = {"seconds": 2.0, "baseline_seconds": 1.0, "warmup_seconds": 1.0, "camera_width": 212, "camera_height": 120}
    for key, value in {**short, **overrides}.items():
        setattr(args, key, value)
    return args


def test_stream_bench_reports_every_stream_with_its_rates() -> None:
    args = _args(no_feats=True, feats_threads=1, resend_unchanged=True, thread_nice=0, flush_images=False)
    res = stream_bench.run(args)
    assert res["resend_unchanged"] is True and res["thread_nice"] == 0 and res["flush_images"] is False
    assert set(res["streams"]) == set(IMAGE_STREAMS)
    assert res["feats_threads"] == 1 and res["force_source"].startswith("simulator ground truth")
    for name in ("wrist", "tactile"):
        s = res["streams"][name]
        assert s["received"] > 0 and s["p95_latency_ms"] is not None and s["p95_latency_ms"] > 0
    for name, s in res["streams"].items():
        # every sample is sent, so nothing counts as unchanged, and the client was current with what it received
        assert s["unchanged_fps"] == 0 and s["current_in_window"] == s["delivered_in_window"]
        assert s["current_fps"] == s["fps"]
        # every received image is traced to the sample it shows, and the rate is read on the source's grid
        assert s["unmatched"] == 0, name
        assert 0 < s["delivered_in_window"] <= s["frames_in_window"]
        assert s["delivered_fraction"] == s["delivered_in_window"] / s["frames_in_window"]
        assert s["fps"] <= 1000.0 / s["period_ms"] + 1e-6
    assert set(res["targets_on_current_images"]) == {"current_fps>=25", "p95_latency_ms<=100 where sent"}
    assert res["produced_fps"]["tactile"] > 0 and res["server_cpu_streaming_cores"] > 0
    # the simulation runs on the demonstration's thread, the view on its own named threads
    assert res["thread_cpu_cores"]["expert-demo"] > 0 and res["thread_cpu_cores"]["live-images"] > 0
    assert res["recording"] is None and res["feats_frames_per_s"] == {"computed": 0.0, "shared": 0.0}
    assert res["recorder_threads_cpu_cores"] is None
    assert res["feats_skipped"] == 0  # no estimator: nothing to skip
    # the machine's own CPU shares over the window (Linux reports the hypervisor's steal)
    assert 0.0 <= res["host_cpu_idle_fraction"] < 1.0 and 0.0 <= res["host_cpu_steal_fraction"] < 1.0


def test_stream_bench_while_recording_estimates_each_frame_once() -> None:
    """Watching while recording: the recorder's FEATS force stream and the live view read the same tactile
    frames, and the second to ask gets the first one's estimate (no second forward pass)."""
    args = _args(seconds=3.0, record=True)
    res = stream_bench.run(args)
    assert res["force_source"].startswith("FEATS estimate")
    # the view's estimator is the recorder's, on the device the lab picks (CUDA when present)
    assert res["feats_device"] == str(feats_device())
    rec = res["recording"]
    assert rec["missing"] == [] and {"tactile", "force", "camera", "width"} <= set(rec["streams"])
    # the derived force stream may lag and skip frames on a loaded machine; the tactile frames are all kept
    assert 0 < rec["streams"]["force"]["count"] <= rec["streams"]["tactile"]["count"]
    feats = res["feats_frames_per_s"]
    assert feats["computed"] > 0 and feats["shared"] > 0
    # every estimate the two readers asked for was made once: the forward passes are at most one per frame
    assert feats["computed"] <= res["produced_fps"]["tactile"] * 1.05
    # the recorder's threads are counted on their own, not as the view's streaming cost
    assert res["recorder_threads_cpu_cores"] > 0
    by_name = sum(v for k, v in res["thread_cpu_cores"].items() if k.startswith("rec-"))
    assert abs(res["recorder_threads_cpu_cores"] - by_name) < 0.01  # the threads named rec-*, whatever they are


def test_stream_bench_runs_feats_on_the_device_it_is_given(monkeypatch: pytest.MonkeyPatch) -> None:
    """``--feats-device`` reaches the view's and the recorder's estimator as an argument: the process's
    environment is left as it was."""
    monkeypatch.delenv(FEATS_DEVICE_ENV, raising=False)
    res = stream_bench.run(_args(seconds=1.0, record=True, feats_device="cpu"))
    assert res["feats_device"] == "cpu" and res["force_source"].startswith("FEATS estimate")
    assert FEATS_DEVICE_ENV not in os.environ


def test_stream_bench_fails_when_the_demonstration_stops(monkeypatch: pytest.MonkeyPatch) -> None:
    """A simulation that dies (a render without an OpenGL context, a task error) stops every stream: the
    bench says so instead of reporting zero rates as the view's."""

    def fail(self: ExpertDemo) -> None:
        raise RuntimeError("no OpenGL context")

    monkeypatch.setattr(ExpertDemo, "_demonstrate", fail)
    with pytest.raises(DeviceError, match="demonstration stopped: RuntimeError: no OpenGL context"):
        stream_bench.run(_args(no_feats=True))


def test_stream_bench_fails_when_its_client_stops(monkeypatch: pytest.MonkeyPatch) -> None:
    """A websocket client that stops (a frame it cannot read, a closed socket) receives nothing more: the
    bench says so instead of reporting the missing images as the view's."""
    decode = viser_client.decode_frame
    frames = [0]

    def fail_after_a_few(frame: bytes) -> list[dict[str, object]]:
        frames[0] += 1
        if frames[0] > 20:
            raise ValueError("unreadable frame")
        return decode(frame)

    monkeypatch.setattr(viser_client, "decode_frame", fail_after_a_few)
    with pytest.raises(CommunicationError, match="websocket client stopped during the measurement: ValueError"):
        stream_bench.run(_args(no_feats=True))
