"""The live view's force estimate: FEATS (:class:`farm_core.force.pipeline.TactileForcePipeline`) on
threads of its own, or the simulator's ground-truth grid while no FEATS weights exist or while they load.

``live-feats`` loads the FEATS pipeline once in the background (importing torch and tracing the network
take seconds) and re-checks for the weights file every ``weights_poll_s`` while it is missing;
``feats_workers`` ``live-feats-run`` threads then estimate the force of the tactile frames in capture order,
each frame waiting at most ``feats_max_wait_s`` for a free worker (while they keep up on average; else only
the newest frame waits) before a newer one takes its place (:class:`app.live.frame_backlog.FrameBacklog`).
The estimates are handed to :attr:`ForceWorker.show` in capture order per rig (a slow estimator skips
frames, counted in :attr:`ForceWorker.skipped`, and never holds up the tactile image). ``stop()`` and
``join()`` end its threads.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.live.config import LiveViewConfig
from app.live.frame_backlog import FrameBacklog
from app.live.threads import lower_priority
from farm_core.devices.samples import TactileFrame
from farm_core.force.paths import SIM_WEIGHTS
from farm_core.rig import Rig

log = logging.getLogger(__name__)

#: a force grid (3x24x32, N per cell; None: none), the total normal force (N; None: none) and its source
ForceResult = tuple[npt.NDArray[np.float64] | None, float | None, str]
#: what an estimate is handed to: (rig, frame, grid, normal force, source), see :data:`ForceResult`
ForceSink = Callable[[Rig, TactileFrame, npt.NDArray[np.float64] | None, float | None, str], None]


def default_feats_weights() -> Path:
    """The shipped sim-trained FEATS weights (:data:`farm_core.force.paths.SIM_WEIGHTS`; no torch loaded)."""
    return SIM_WEIGHTS


@dataclass(frozen=True)
class ForceSource:
    """Where the force shown comes from: ``kind`` ``feats`` | ``ground truth`` | ``none``, and why."""

    kind: str
    detail: str


class ForceWorker:
    """Force estimates of tactile frames (see the module docstring).

    ``pipeline`` overrides the FEATS pipeline (anything callable on a TactileFrame returning an object with
    ``estimate.grid_n`` and ``normal_force_n``); ``show`` receives the estimates.
    """

    def __init__(self, config: LiveViewConfig, show: ForceSink, pipeline: Any = None) -> None:
        self.config = config
        self.show = show
        self._stop = threading.Event()
        self._pipeline: Any = pipeline
        self._pipeline_given = pipeline is not None
        #: pipelines for tactile sensors with their own marker reference, by the reference's digest (a
        #: pipeline that failed to build: the loaded one, which reads shear against the shipped pattern)
        self.sensor_pipelines: dict[str, Any] = {}
        self._pipeline_lock = threading.Lock()
        self._sensor_build_lock = threading.Lock()
        self._loader: threading.Thread | None = None
        self._backlog: FrameBacklog[tuple[Rig, TactileFrame]] = FrameBacklog(
            round(config.feats_max_wait_s * 1e9), max(1, config.feats_workers)
        )
        self._threads_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        #: estimates finished after a newer frame had been shown (counted under ``_apply_lock``)
        self._skipped_late = 0
        #: estimates shown in capture order, the newest frame's last
        self._apply_lock = threading.Lock()
        #: the rig and capture time of the frame shown last (a rig of another activity has its own clock)
        self._applied: tuple[Rig, int] | None = None
        self._weights = config.feats_weights or default_feats_weights()
        if pipeline is not None:
            self.source = ForceSource("feats", "FEATS estimate (pipeline given)")
        elif not config.use_feats:
            self.source = ForceSource("ground truth", "simulator ground truth (FEATS switched off)")
        else:
            self.source = ForceSource("ground truth", "simulator ground truth while FEATS loads")

    @property
    def pipeline(self) -> Any:
        """The loaded FEATS pipeline (None while it loads or without FEATS)."""
        with self._pipeline_lock:
            return self._pipeline

    @property
    def skipped(self) -> int:
        """Tactile frames FEATS had no time for: a newer frame took the place of a waiting one (after
        ``feats_max_wait_s`` while the workers keep up on average, at once while they do not), or a worker
        finished a frame after a newer one had been shown."""
        return self._backlog.dropped + self._skipped_late

    def estimate(self, rig: Rig, frame: TactileFrame) -> None:
        """The force of ``frame``: from the ground truth inline, or from FEATS on a ``live-feats-run`` thread
        once it is loaded (starting its loader on first use)."""
        self._ensure_loader()
        with self._pipeline_lock:
            pipe = self._pipeline
        if pipe is not None and frame.image is not None:
            self.queue(rig, frame)
            return
        grid, fz, source = self.force_of(frame, rig)
        self.apply_in_order(rig, frame, grid, fz, source)

    def force_of(self, frame: TactileFrame, rig: Rig | None = None) -> ForceResult:
        """Force grid (3x24x32, N per cell, normal negative when pressing), total normal force (N) and the
        source (``feats`` | ``ground truth`` | ``none``) for one tactile frame of ``rig`` (runs FEATS on the
        caller's thread when it is loaded, registered to the rig's tactile marker reference if it has one)."""
        return self._force_with(self._pipeline_for(rig), frame)

    @staticmethod
    def _force_with(pipe: Any, frame: TactileFrame) -> ForceResult:
        """:meth:`force_of` with the pipeline already picked (None: FEATS not loaded)."""
        if pipe is not None and frame.image is not None:
            tf = pipe(frame)
            return np.asarray(tf.estimate.grid_n, dtype=np.float64), float(tf.normal_force_n), "feats"
        if frame.grid_gt_n is not None:
            grid = np.asarray(frame.grid_gt_n, dtype=np.float64)
            return grid, float(grid[2].sum()), "ground truth"
        return None, None, "none"

    def queue(self, rig: Rig, frame: TactileFrame) -> None:
        """Hand ``frame`` of ``rig`` to the ``live-feats-run`` workers (started on first use)."""
        self._backlog.put((rig, frame), time.monotonic_ns())
        with self._threads_lock:
            while not self._stop.is_set() and len(self._threads) < self._backlog.workers:
                th = threading.Thread(target=self._feats_loop, name="live-feats-run", daemon=True)
                self._threads.append(th)
                th.start()

    def apply_in_order(
        self,
        rig: Rig,
        frame: TactileFrame,
        grid: npt.NDArray[np.float64] | None,
        fz: float | None,
        source: str,
    ) -> None:
        """:attr:`show` the estimate, unless a newer frame was shown meanwhile (then it counts as skipped)."""
        with self._apply_lock:
            if self._applied is not None and self._applied[0] is rig and frame.t_ns <= self._applied[1]:
                self._skipped_late += 1
                return
            self._applied = (rig, frame.t_ns)
            self.show(rig, frame, grid, fz, source)

    def _feats_loop(self) -> None:
        lower_priority(self.config.thread_nice)
        while not self._stop.is_set():
            if not self._backlog.wait(0.5, self._stop) or self._stop.is_set():
                continue
            job = self._backlog.take(time.monotonic_ns())
            if job is None:  # another worker took it
                continue
            rig, frame = job
            try:
                # a sensor's own pipeline is built on first use (seconds): not an estimate's time
                pipe = self._pipeline_for(rig)
                t0 = time.monotonic_ns()
                grid, fz, source = self._force_with(pipe, frame)
                self._backlog.done(time.monotonic_ns() - t0)
                self.apply_in_order(rig, frame, grid, fz, source)
            except Exception:
                log.exception("live view FEATS update failed")
                self._stop.wait(1.0)

    # -- loading ----------------------------------------------------------------------------------------
    def _ensure_loader(self) -> None:
        if self._pipeline is not None or not self.config.use_feats:
            return
        if self._loader is None or not self._loader.is_alive():
            self._loader = threading.Thread(target=self.load_feats, name="live-feats", daemon=True)
            self._loader.start()

    def load_feats(self) -> None:
        """Build the FEATS pipeline (once the weights exist) and warm it up (what the ``live-feats`` thread
        runs)."""
        failed_mtime: float | None = None
        while not self._stop.is_set() and self._pipeline is None:
            w = self._weights
            if not w.is_file():
                self.source = ForceSource(
                    "ground truth", f"simulator ground truth: no FEATS weights yet ({w.name} not trained)"
                )
            elif failed_mtime != w.stat().st_mtime:
                mtime = w.stat().st_mtime
                try:
                    from farm_core.force.estimator import shared_estimator
                    from farm_core.force.pipeline import TactileForcePipeline

                    # the recorder's estimator too: built (and warmed up) once per process
                    pipe = TactileForcePipeline(
                        shared_estimator(w, threads=self.config.feats_threads, device=self.config.feats_device)
                    )
                except Exception as err:  # a broken estimator must not stop the view
                    log.warning("live view shows ground-truth force: FEATS failed to load from %s: %s", w, err)
                    failed_mtime = mtime
                    self.source = ForceSource("ground truth", f"simulator ground truth: FEATS failed ({err})")
                else:
                    with self._pipeline_lock:
                        self._pipeline = pipe
                    dev = pipe.estimator.device.type
                    self.source = ForceSource("feats", f"FEATS estimate ({w.name}, {dev})")
                    log.info("live view: FEATS force estimate from %s on %s", w, dev)
                    return
            self._stop.wait(self.config.weights_poll_s)

    def _pipeline_for(self, rig: Rig | None) -> Any:
        """The FEATS pipeline for ``rig``'s tactile sensor (None while FEATS loads): the loaded one, or, for
        a sensor with its own marker reference and weights with a marker shear, the shared estimator
        registered to that pattern. That one is built on first use on the caller's thread (the FEATS thread:
        seconds, while newer frames replace the waiting one); if it fails, the loaded pipeline is used and
        ``source`` says so."""
        with self._pipeline_lock:
            pipe = self._pipeline
        reference = getattr(rig.tactile, "marker_reference", None) if rig is not None else None
        if pipe is None or reference is None or self._pipeline_given or pipe.estimator.shear is None:
            return pipe
        if pipe.estimator.marker_reference_digest == reference.digest:
            return pipe
        with self._pipeline_lock:
            own = self.sensor_pipelines.get(reference.digest)
        if own is None:
            with self._sensor_build_lock:  # one build per sensor, whichever FEATS worker asks first
                with self._pipeline_lock:
                    own = self.sensor_pipelines.get(reference.digest)
                if own is None:
                    own = self._build_sensor_pipeline(pipe, reference)
                    with self._pipeline_lock:
                        self.sensor_pipelines[reference.digest] = own
        return own

    def _build_sensor_pipeline(self, pipe: Any, reference: Any) -> Any:
        """The shared estimator registered to ``reference``, or ``pipe`` (and ``source`` says why)."""
        from farm_core.force.estimator import shared_estimator
        from farm_core.force.pipeline import TactileForcePipeline

        try:
            est = shared_estimator(
                self._weights,
                threads=self.config.feats_threads,
                marker_reference=reference,
                device=self.config.feats_device,
            )
            return TactileForcePipeline(est)
        except Exception as err:  # the shipped pattern's shear beats no force at all
            log.warning("live view: FEATS with the sensor's marker reference failed (%s): shipped one used", err)
            self.source = ForceSource(
                "feats", f"FEATS estimate ({self._weights.name}; the sensor's marker reference failed: {err})"
            )
            return pipe

    def stop(self) -> None:
        """Tell the loader and the workers to end (they do within their next wait)."""
        self._stop.set()
        self._backlog.wake_all()

    def join(self, timeout_s: float = 2.0) -> None:
        """Wait up to ``timeout_s`` for each thread after :meth:`stop`."""
        with self._threads_lock:  # no worker starts after _stop is set, so this list is complete
            threads = list(self._threads)
        for th in [*threads, *([self._loader] if self._loader is not None else [])]:
            th.join(timeout=timeout_s)
