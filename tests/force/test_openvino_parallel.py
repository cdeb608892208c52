"""The OpenVINO runner estimates frames of concurrent callers at once, each on its own infer request."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from farm_core.force.estimator import default_parallel_frames
from farm_core.force.network import FeatsUNet
from farm_core.force.openvino_runner import OpenVinoRunner


class _Watched:
    """An infer request that counts how many calls run inside requests like it at once."""

    inside = 0
    most = 0
    lock = threading.Lock()

    def __init__(self, req: Any, both_in: threading.Barrier | None) -> None:
        self.req, self.both_in = req, both_in

    def infer(self, inputs: dict[int, Any]) -> Any:
        with _Watched.lock:
            _Watched.inside += 1
            _Watched.most = max(_Watched.most, _Watched.inside)
        try:
            if self.both_in is not None:
                self.both_in.wait(timeout=30)  # both callers are inside a request at the same time
            return self.req.infer(inputs)
        finally:
            with _Watched.lock:
                _Watched.inside -= 1


@pytest.fixture()
def runner_factory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Any:
    monkeypatch.setenv("FARM_CACHE_DIR", str(tmp_path))
    torch.manual_seed(0)
    model = FeatsUNet().eval()
    _Watched.inside = _Watched.most = 0

    def make(parallel: int, both_in: threading.Barrier | None) -> OpenVinoRunner:
        runner = OpenVinoRunner(model, threads=1, parallel=parallel)
        compile_one = runner._compile
        monkeypatch.setattr(runner, "_compile", lambda u8: _Watched(compile_one(u8), both_in))
        return runner

    return make


def _two_callers(runner: OpenVinoRunner, crops: np.ndarray) -> list[np.ndarray]:
    out: list[np.ndarray] = [np.empty(0), np.empty(0)]
    errors: list[BaseException] = []

    def call(i: int) -> None:
        try:
            out[i] = runner.infer_u8(crops[i : i + 1])
        except BaseException as err:
            errors.append(err)

    threads = [threading.Thread(target=call, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors
    return out


def test_two_callers_run_at_once_and_get_the_serial_results(runner_factory: Any) -> None:
    crops = np.random.default_rng(0).integers(0, 256, (2, 240, 320, 3), dtype=np.uint8)
    serial = runner_factory(1, None).infer_u8(crops)
    runner = runner_factory(2, threading.Barrier(2))
    got = _two_callers(runner, crops)
    assert _Watched.most == 2 and runner.requests == 2
    np.testing.assert_array_equal(np.concatenate(got), serial)


def test_one_request_serialises_the_callers(runner_factory: Any) -> None:
    crops = np.random.default_rng(1).integers(0, 256, (2, 240, 320, 3), dtype=np.uint8)
    runner = runner_factory(1, None)
    _two_callers(runner, crops)
    assert _Watched.most == 1 and runner.requests == 1


def test_the_default_holds_as_many_frames_as_the_spare_cores(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert default_parallel_frames(1) == 1  # one core stays with the simulation
    monkeypatch.setattr("os.cpu_count", lambda: 9)
    assert default_parallel_frames(4) == 2 and default_parallel_frames(16) == 1
