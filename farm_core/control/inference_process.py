"""Policy inference in a child process, so that the control loops never compete with it for the GIL.

A diffusion policy's chunk is thousands of small torch operations; each one takes the interpreter lock for
a moment, so inference on a thread of the control process delays the 25 Hz gripper loop by whole
switch intervals. :class:`ProcessChunkPolicy` runs the policy in a spawned process (fresh interpreter,
its own torch threads, lowered CPU priority) and is itself a :class:`~farm_core.control.actions.ChunkPolicy`:
``predict_chunk`` sends the observation over a pipe and waits for the chunk, and waiting on a pipe holds
no lock. The LeRobot async-inference server and UMI's policy process separate inference the same way.

The policy is built in the child by ``factory(*args, **kwargs)``: a module-level callable and picklable
arguments (a checkpoint path, a config), never a live model.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from farm_core.errors import FarmError

#: seconds the child may take to import and build its policy before the start counts as failed
START_TIMEOUT_S = 300.0
#: seconds to wait for the child to exit after "close" before it is terminated
CLOSE_TIMEOUT_S = 5.0


class InferenceProcessError(FarmError):
    """The inference process failed to start, crashed, or its policy raised."""


def _serve(
    conn: Connection,
    factory: Callable[..., Any],
    args: tuple[Any, ...],
    kwargs: dict[str, Any],
    threads: int,
    nice: int,
) -> None:
    """Child main loop: build the policy, then answer ("predict", obs) with ("ok", chunk, seconds)."""
    try:
        if nice and hasattr(os, "nice"):
            os.nice(nice)
        import torch

        torch.set_num_threads(max(1, threads))
        policy = factory(*args, **kwargs)
        conn.send(("ready", str(getattr(policy, "description", type(policy).__name__))))
    except BaseException as err:  # report any start failure to the parent instead of dying silently
        conn.send(("error", f"{type(err).__name__}: {err}\n{traceback.format_exc()}"))
        return
    while True:
        try:
            msg = conn.recv()
        except EOFError:  # parent gone
            return
        if msg[0] == "close":
            return
        if msg[0] != "predict":
            conn.send(("error", f"unknown request '{msg[0]}'"))
            continue
        t0 = time.perf_counter()
        try:
            chunk = np.asarray(policy.predict_chunk(msg[1]))
        except Exception as err:  # the policy's own failure goes back to the caller
            conn.send(("error", f"{type(err).__name__}: {err}\n{traceback.format_exc()}"))
            continue
        conn.send(("ok", chunk, time.perf_counter() - t0))


class ProcessChunkPolicy:
    """A chunk policy running in a child process.

    ``factory(*args, **kwargs)`` builds the policy inside the child, which uses ``threads`` torch threads
    and runs ``nice`` steps below the parent's priority. ``predict_chunk(obs)`` returns the child's
    ``(n_actions, action_dim)`` chunk; the child's own compute time of the last call is
    ``last_inference_s``. Close with :meth:`close` or use as a context manager.
    """

    def __init__(
        self,
        factory: Callable[..., Any],
        *args: Any,
        threads: int = 1,
        nice: int = 10,
        start_timeout_s: float = START_TIMEOUT_S,
        **kwargs: Any,
    ) -> None:
        ctx = mp.get_context("spawn")  # never fork a process that holds MuJoCo/EGL or torch threads
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(
            target=_serve,
            args=(child, factory, args, kwargs, threads, nice),
            name="farm-inference",
            daemon=True,
        )
        self._proc.start()
        child.close()
        self.last_inference_s: float | None = None
        self.description = ""
        if not self._conn.poll(start_timeout_s):
            self.close()
            raise InferenceProcessError(f"the inference process did not start within {start_timeout_s:.0f} s")
        msg = self._recv()
        if msg[0] != "ready":
            self.close()
            raise InferenceProcessError(f"the inference process could not build its policy: {msg[1]}")
        self.description = str(msg[1])

    def _recv(self) -> tuple[Any, ...]:
        try:
            msg: tuple[Any, ...] = self._conn.recv()
        except (EOFError, OSError) as err:
            code = self._proc.exitcode
            raise InferenceProcessError(f"the inference process died (exit code {code})") from err
        return msg

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def predict_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The child policy's chunk for ``obs`` (see :class:`~farm_core.control.actions.ChunkPolicy`)."""
        if not self._proc.is_alive():
            raise InferenceProcessError(f"the inference process is not running (exit code {self._proc.exitcode})")
        try:
            self._conn.send(("predict", obs))
        except (BrokenPipeError, OSError) as err:
            raise InferenceProcessError("the inference process closed its pipe") from err
        msg = self._recv()
        if msg[0] != "ok":
            raise InferenceProcessError(f"policy inference failed in the child process: {msg[1]}")
        self.last_inference_s = float(msg[2])
        return np.asarray(msg[1])

    def close(self) -> None:
        """Stop the child (politely, then by force); idempotent."""
        if self._proc.is_alive():
            with contextlib.suppress(BrokenPipeError, OSError):
                self._conn.send(("close",))
            self._proc.join(CLOSE_TIMEOUT_S)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(CLOSE_TIMEOUT_S)
        self._conn.close()

    def __enter__(self) -> ProcessChunkPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
