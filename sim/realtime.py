"""Real-time mode of the simulated world: a background thread that steps physics paced to the wall clock,
and the autostart that runs it while at least one simulated device is connected."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from farm_core.errors import DeviceError

log = logging.getLogger(__name__)


class RealtimeStepper:
    """Runs ``step(n)`` (n physics steps, taking the world lock) on a thread so that the sim clock
    ``now_ns()`` keeps pace with the wall clock; more than ``max_lag_s`` behind, it drops the lag and counts
    an overrun."""

    def __init__(
        self, step: Callable[[int], None], now_ns: Callable[[], int], timestep_ns: int, max_lag_s: float
    ) -> None:
        self._step = step
        self._now_ns = now_ns
        self._timestep_ns = timestep_ns
        self._max_lag_s = max_lag_s
        self.thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self.overruns = 0
        self._auto_rate: float | None = None
        self._n_devices = 0

    def start(self, rate: float = 1.0) -> None:
        """Start the thread at ``rate`` x real time; idempotent."""
        if self.thread is not None:
            return
        if rate <= 0:
            raise ValueError("rate must be > 0")
        self._stop.clear()
        self._error = None
        t = threading.Thread(target=self._loop, args=(rate,), name="sim-realtime", daemon=True)
        self.thread = t
        t.start()

    def stop(self) -> None:
        """Stop the thread (idempotent); re-raises an exception the thread died with."""
        t = self.thread
        if t is None:
            return
        self._stop.set()
        t.join(timeout=10.0)
        self.thread = None
        err, self._error = self._error, None
        if err is not None:
            raise DeviceError(f"the simulation thread failed: {err}") from err

    def _loop(self, rate: float) -> None:
        chunk_ns = 10_000_000
        max_lag_ns = round(self._max_lag_s * 1e9)
        try:
            wall0 = time.perf_counter_ns()
            sim0 = self._now_ns()
            while not self._stop.is_set():
                target = sim0 + round((time.perf_counter_ns() - wall0) * rate)
                now = self._now_ns()
                if target - now > max_lag_ns:
                    self.overruns += 1
                    wall0, sim0 = time.perf_counter_ns(), now
                    continue
                if now < target:
                    n = max(1, min(target - now, chunk_ns) // self._timestep_ns)
                    self._step(int(n))
                else:
                    time.sleep(min(0.002, (now - target) / 1e9 / rate))
        except BaseException as err:
            log.exception("simulation thread failed")
            self._error = err

    def set_autostart(self, rate: float | None) -> None:
        """With a rate, the first :meth:`device_connected` starts the thread and the last disconnect stops it."""
        self._auto_rate = rate

    def device_connected(self) -> None:
        """Count a connected device (the first one starts the thread under autostart)."""
        self._n_devices += 1
        if self._auto_rate is not None and self._n_devices == 1:
            self.start(self._auto_rate)

    def device_disconnected(self) -> None:
        """Count a disconnected device (the last one stops the thread under autostart)."""
        self._n_devices = max(0, self._n_devices - 1)
        if self._auto_rate is not None and self._n_devices == 0:
            self.stop()
