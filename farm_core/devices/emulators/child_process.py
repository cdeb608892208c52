"""An emulator running as a child process: started, waited for until it says it is ready, then stopped.

The child's standard input is a pipe it may read commands from; its closing tells the child that its
owner ended (the emulators watch for it, so none outlives the command that started it, even one killed
with SIGKILL). Its standard output is read line by line by a thread: every line goes to ``log_path``, and
lines after the ready line are kept for :meth:`EmulatorProcess.request`. Standard error goes to the log.
"""

from __future__ import annotations

import contextlib
import os
import queue
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

from farm_core.errors import DeviceError


class EmulatorProcess:
    """One emulator child process (see the module docstring)."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.argv = argv
        self.log_path = log_path
        self.env = env
        self._proc: subprocess.Popen[str] | None = None
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._log: IO[str] | None = None
        self._reader: threading.Thread | None = None
        self._request_lock = threading.Lock()

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self, is_ready: Callable[[str], bool], timeout_s: float) -> str:
        """Start the child and wait until a line of its output passes ``is_ready``; returns that line.

        Raises :class:`DeviceError` (with the log's tail) when the child exits or stays silent too long.
        """
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = self.log_path.open("a", buffering=1)
        env = dict(os.environ, **(self.env or {}))
        self._proc = subprocess.Popen(
            self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True, env=env
        )
        self._reader = threading.Thread(target=self._read, name=f"emulator-{self.name}", daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.stop()
                raise DeviceError(self._failure(f"not ready within {timeout_s:.0f} s")) from None
            if line is None:
                code = self._proc.wait()
                self.stop()
                raise DeviceError(self._failure(f"exited with status {code} before it was ready"))
            if is_ready(line):
                return line

    def _read(self) -> None:
        proc, log = self._proc, self._log
        assert proc is not None and proc.stdout is not None and log is not None
        for line in proc.stdout:
            with contextlib.suppress(ValueError):  # the log was closed by stop()
                log.write(line)
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def _failure(self, what: str) -> str:
        tail = ""
        with contextlib.suppress(OSError):
            tail = " | ".join(self.log_path.read_text().strip().splitlines()[-5:])
        return f"emulator '{self.name}' ({' '.join(self.argv[:3])} ...) {what}; its log {self.log_path}: {tail}"

    def request(self, line: str, timeout_s: float = 5.0) -> str:
        """Write one command line to the child and return the next line it answers."""
        with self._request_lock:
            proc = self._proc
            if proc is None or proc.stdin is None or proc.poll() is not None:
                raise DeviceError(f"emulator '{self.name}' is not running")
            proc.stdin.write(line.rstrip("\n") + "\n")
            proc.stdin.flush()
            try:
                answer = self._lines.get(timeout=timeout_s)
            except queue.Empty:
                raise DeviceError(f"emulator '{self.name}' did not answer {line!r} within {timeout_s:.0f} s") from None
            if answer is None:
                raise DeviceError(f"emulator '{self.name}' exited while answering {line!r}")
            return answer

    def stop(self, timeout_s: float = 10.0) -> None:
        """Close the child's standard input (it exits), then terminate or kill it if it lingers."""
        proc, self._proc = self._proc, None
        if proc is not None:
            if proc.stdin is not None:
                with contextlib.suppress(OSError):
                    proc.stdin.close()
            try:
                proc.wait(timeout=timeout_s / 2)
            except subprocess.TimeoutExpired:
                proc.terminate()
                try:
                    proc.wait(timeout=timeout_s / 2)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        if self._reader is not None:
            self._reader.join(timeout=2.0)
            self._reader = None
        if self._log is not None:
            self._log.close()
            self._log = None
