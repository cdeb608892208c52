"""The emulated GelSight Mini's frames as a stream: PNG images written into a named pipe at the sensor rate.

A GelSight Mini is a USB camera that the driver reads through ``cv2.VideoCapture``; when it stops
delivering, the driver's read waits and its frames grow old, which is what a deployment must notice. The
emulated rig plays the tactile frames of a recorded episode (the PNG sequence of
:mod:`farm_core.devices.emulators.episode_playback`) the same way: :class:`TactileStream` writes the PNG
files, one after the other and in a loop, into a FIFO at ``rate_hz``, and the driver reads the FIFO with
OpenCV's FFmpeg backend (a ``png_pipe``, lossless, so the pixels are those of the episode). ``stall()``
stops writing, as a sensor that hangs, and ``resume()`` carries on. A reader that goes away (the driver
disconnected) is waited for again. numpy-free: it runs in the bus host, which starts quickly.

The reader must not buffer ahead: :data:`FFMPEG_CAPTURE_OPTIONS` (OpenCV's
``OPENCV_FFMPEG_CAPTURE_OPTIONS``) makes FFmpeg probe a few bytes instead of seconds of frames.
"""

from __future__ import annotations

import errno
import glob
import os
import threading
import time
from pathlib import Path

#: what OpenCV's FFmpeg backend needs to read the pipe frame by frame (no seconds-long probe buffer)
FFMPEG_CAPTURE_OPTIONS = "probesize;32|analyzeduration;0|fflags;nobuffer"


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


class TactileStream:
    """Writes the PNG files matching ``pattern`` (a ``%05d`` sequence) into the FIFO ``fifo`` at ``rate_hz``."""

    def __init__(self, pattern: str, fifo: str | Path, rate_hz: float) -> None:
        folder = Path(pattern).parent
        self.frames = [Path(p).read_bytes() for p in sorted(glob.glob(str(folder / "*.png")))]
        if not self.frames:
            raise FileNotFoundError(f"no PNG frames in {folder} for the tactile stream")
        self.fifo = Path(fifo)
        self.period_s = 1.0 / rate_hz
        self._stalled = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_written = 0

    def start(self) -> TactileStream:
        """Create the FIFO (replacing a stale one) and start writing when a reader opens it."""
        self.fifo.unlink(missing_ok=True)
        os.mkfifo(self.fifo)
        self._thread = threading.Thread(target=self._run, name="tactile-stream", daemon=True)
        self._thread.start()
        return self

    def stall(self) -> None:
        """Stop delivering frames (the reader's next read waits) until :meth:`resume`."""
        self._stalled.set()

    def resume(self) -> None:
        self._stalled.clear()

    @property
    def stalled(self) -> bool:
        return self._stalled.is_set()

    def stop(self) -> None:
        """Stop writing and remove the FIFO (a reader then sees the end of its stream)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.fifo.unlink(missing_ok=True)

    def _open_writer(self) -> int | None:
        """The FIFO's write end once a reader has it open; None when stopping first."""
        while not self._stop.is_set():
            try:
                fd = os.open(self.fifo, os.O_WRONLY | os.O_NONBLOCK)
            except OSError as err:
                if err.errno != errno.ENXIO:  # ENXIO: no reader yet
                    raise
                time.sleep(0.02)
                continue
            os.set_blocking(fd, True)
            return fd
        return None

    def _write_frames(self, fd: int) -> None:
        """Write frames at the rate until the reader goes away or the stream stops."""
        i = 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            if self._stalled.is_set():
                time.sleep(0.01)
                next_t = time.monotonic()
                continue
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            try:
                _write_all(fd, self.frames[i % len(self.frames)])
            except OSError:  # the reader went away (BrokenPipeError) or the pipe failed
                return
            self.frames_written += 1
            i += 1
            next_t = max(next_t + self.period_s, time.monotonic() - self.period_s)

    def _run(self) -> None:
        while not self._stop.is_set():
            fd = self._open_writer()
            if fd is None:
                return
            try:
                self._write_frames(fd)
            finally:
                os.close(fd)
