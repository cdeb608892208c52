"""One line per kind of MCAP write failure, not one per message.

The foxglove SDK does not raise from ``Channel.log`` when its MCAP sink cannot write (a full disk): it logs
a warning on ``foxglove.log_sink_set`` for every message logged after that, thousands a minute while a rig
records. The recorder learns of the failure at its next flush and stops the episode (the first warning
already says why); the repeats only flood the log, and a process whose standard error is a pipe nobody
reads (a subprocess) blocks on them. :func:`limit_sink_warnings` lets the first warning of each text
through and counts the repeats, which the next one let through after the window reports.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

#: the logger the foxglove SDK reports sink errors on
SINK_LOGGER = "foxglove.log_sink_set"
#: a warning with the same text as one let through less than this long ago (s) is counted, not shown
REPEAT_WINDOW_S = 60.0


class RepeatLimiter(logging.Filter):
    """Lets a record through when no record with the same message was let through within ``window_s``;
    the one let through after a window names how many were held back. Thread-safe."""

    def __init__(self, window_s: float = REPEAT_WINDOW_S, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        if window_s <= 0:
            raise ValueError(f"the repeat window must be > 0 s, got {window_s}")
        self.window_s = window_s
        self._clock = clock
        self._lock = threading.Lock()
        #: message -> (when it was last let through, repeats held back since)
        self._seen: dict[str, tuple[float, int]] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        now = self._clock()
        with self._lock:
            last = self._seen.get(message)
            if last is not None and now - last[0] < self.window_s:
                self._seen[message] = (last[0], last[1] + 1)
                return False
            held = 0 if last is None else last[1]
            self._seen[message] = (now, 0)
        if held:
            record.msg = f"{message} ({held} more like it in the last {self.window_s:g} s not shown)"
            record.args = None
        return True

    def held_back(self, message: str) -> int:
        """Records with ``message`` held back since the last one let through."""
        with self._lock:
            return self._seen.get(message, (0.0, 0))[1]


_installed: RepeatLimiter | None = None
_install_lock = threading.Lock()


def limit_sink_warnings() -> RepeatLimiter:
    """Install the :class:`RepeatLimiter` on the SDK's sink logger (once per process; returns it)."""
    global _installed
    with _install_lock:
        if _installed is None:
            _installed = RepeatLimiter()
            logging.getLogger(SINK_LOGGER).addFilter(_installed)
        return _installed
