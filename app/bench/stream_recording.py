"""The demonstration that ``farm bench stream`` watches, recorded while it streams (as the lab records while
a person watches), and what the recording kept."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

from sim.recording import derived_streams


class BenchRecording:
    """The demonstration recorded while it streams, as the lab does (thread mode, the derived streams on);
    the FEATS estimator on ``feats_device`` (None: farm_core's default)."""

    def __init__(self, rig: Any, task: str, feats_device: str | None = None) -> None:
        from farm_core.recording import Recorder, RecorderConfig

        self.missing: list[str] = []
        self.feats_device = feats_device
        self.root = Path(tempfile.mkdtemp(prefix="farm-bench-stream-"))
        self.recorder = Recorder(
            rig,
            self.root,
            RecorderConfig(required=("camera", "tactile", "pose"), record_arm=False),
            derived=derived_streams(rig, False, False, self.missing, feats_device=feats_device),
        )
        self.recorder.start(task=task, operator="bench stream")

    @property
    def estimator(self) -> Any:
        """The recorder's FEATS estimator (the process's shared one for the rig's tactile sensor)."""
        from farm_core.force.pipeline import TactileForcePipeline

        return TactileForcePipeline.for_sensor(self.recorder.rig.tactile, device=self.feats_device).estimator

    def abandon(self) -> None:
        """Discard an episode still open and remove the folder (nothing to do after :meth:`finish`)."""
        if self.recorder.recording:
            self.recorder.discard()
        self.recorder.stop()
        shutil.rmtree(self.root, ignore_errors=True)

    def finish(self) -> dict[str, Any]:
        """Save the episode and report each stream's count, rate and dropped frames; the folder is removed."""
        try:
            try:
                meta = self.recorder.save()
            finally:
                self.recorder.stop()
            return {
                "streams": {
                    name: {"count": st.count, "rate_hz": round(st.rate_hz, 2), "dropped_frames": st.dropped_frames}
                    for name, st in meta.streams.items()
                },
                "missing": self.missing,
            }
        finally:
            shutil.rmtree(self.root, ignore_errors=True)
