"""The simulation side of the paper's experiment (:func:`farm_core.eval.experiment.run_experiment`)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from sim.evaluation.checkpoint import evaluate_checkpoint
from sim.recording import ExpertDemoPlan, record_expert_demos, sim_rig_settings


class SimBackend:
    """Records expert demonstrations on the simulated rig and evaluates checkpoints on the simulated tasks
    (:class:`farm_core.eval.experiment.ExperimentBackend`); ``progress`` gets the recorder's lines."""

    def __init__(self, device: str | None = None, progress: Callable[[str], None] = lambda _line: None) -> None:
        self.device = device
        self.progress = progress

    def record(self, task: str, n: int, out_dir: Path, seed: int, max_seconds: float | None) -> dict[str, Any]:
        rig_name, settings = sim_rig_settings("sim")
        # cut demonstrations are kept (they end before the task does)
        plan = ExpertDemoPlan(
            task=task, episodes=n, seed=seed, keep_failed=max_seconds is not None, max_seconds=max_seconds
        )
        return record_expert_demos(plan, out_dir, settings, rig_name=rig_name, progress=self.progress)

    def evaluate(
        self,
        checkpoint: Path,
        task: str,
        n: int,
        seed: int,
        out_dir: Path,
        max_duration_s: float | None,
        mode: str = "env",
        latency_s: float | None = 0.0,
    ) -> dict[str, Any]:
        result = evaluate_checkpoint(
            checkpoint,
            task,
            n,
            seed,
            out=out_dir,
            max_duration_s=max_duration_s,
            device=self.device,
            mode=mode,
            latency_s=latency_s,
        )
        return result.to_dict()
