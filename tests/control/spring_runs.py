"""Shared set-up of the control tests: the analytic spring model rig driven by the real-time policy runner."""

from __future__ import annotations

import numpy as np

from farm_core.control.actions import ActionLayout, ChunkPolicy
from farm_core.control.observation import VariantObservationBuilder
from farm_core.control.runner import PolicyRunner
from farm_core.control.runner_config import RunnerConfig, RunResult
from farm_core.control.spring_model import SpringModel, build_spring_rig


def start_pose() -> np.ndarray:
    """The spring model arm's start pose in the robot base (4x4, m): 0.5 m ahead, 0.3 m up, identity rotation."""
    T = np.eye(4)
    T[:3, 3] = (0.5, 0.0, 0.3)
    return T


def run_realtime_on_spring_model(
    policy: ChunkPolicy, layout: ActionLayout, duration_s: float
) -> tuple[RunResult, SpringModel]:
    """Run ``policy`` in real time on a fresh spring model rig (``farm`` observations, blank force images) with a
    prefetch margin that leaves slack for a loaded test machine; returns the result and the model."""
    rig, model = build_spring_rig(realtime=True, T_base_ee0=start_pose())
    rig.connect()
    model.start_realtime()
    try:
        runner = PolicyRunner(
            rig,
            policy,
            layout,
            VariantObservationBuilder("farm", force_image_fn=lambda g: np.zeros((96, 96, 3), np.uint8)),
            config=RunnerConfig(prefetch_margin_steps=4),
        )
        return runner.run_realtime(duration_s=duration_s), model
    finally:
        model.stop()
        rig.disconnect()
