"""The emulated GelSight's stream: PNG frames in a pipe, read by the real GelSight driver through OpenCV,
pixel for pixel; ``stall`` stops the frames (the driver's newest frame grows old) and ``resume`` restarts them."""

from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from farm_core.devices.emulators.tactile_stream import FFMPEG_CAPTURE_OPTIONS, TactileStream
from farm_core.devices.gelsight import GelSightMini


def _frames(folder: Path, n: int = 8) -> list[np.ndarray]:
    folder.mkdir()
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(n)]
    for i, img in enumerate(images):
        assert cv2.imwrite(str(folder / f"{i:05d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return images


def test_the_gelsight_driver_reads_the_stream_and_sees_it_stall(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("OPENCV_FFMPEG_CAPTURE_OPTIONS", FFMPEG_CAPTURE_OPTIONS)
    images = _frames(tmp_path / "tactile")
    stream = TactileStream(str(tmp_path / "tactile" / "%05d.png"), tmp_path / "tactile.pngpipe", 25.0).start()
    settings = {"source": str(stream.fifo), "raw": False, "loop": False, "rate_hz": 25.0}
    try:
        with GelSightMini.from_settings("emu.tactile", settings) as gel:
            frames = [gel.read(timeout_s=5.0) for _ in range(12)]
            period_s = float(np.median(np.diff([f.t_ns for f in frames]))) * 1e-9
            assert period_s == pytest.approx(0.04, rel=0.3)
            last = frames[-1].image
            assert last is not None and any(np.array_equal(last, img) for img in images)  # lossless
            stream.stall()
            time.sleep(0.5)
            latest = gel.latest_sample()
            assert latest is not None and time.monotonic_ns() - latest.t_ns > 300_000_000  # no new frame
            resumed_ns = time.monotonic_ns()
            stream.resume()
            # a frame that was on its way when the stream stalled may come first: the next ones are new
            fresh = gel.read(timeout_s=5.0)
            while fresh.t_ns < resumed_ns and time.monotonic_ns() - resumed_ns < 5_000_000_000:
                fresh = gel.read(timeout_s=5.0)
            assert fresh.t_ns >= resumed_ns and gel.error is None
    finally:
        stream.stop()
    assert not os.path.exists(stream.fifo)
