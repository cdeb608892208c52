"""Shared set-up of the control tests: the analytic plant rig driven by the real-time policy runner."""

from __future__ import annotations

import numpy as np

from farm_core.control.actions import ActionLayout, ChunkPolicy
from farm_core.control.observation import VariantObservationBuilder
from farm_core.control.plant import SpringPlant, build_plant_rig
from farm_core.control.runner import PolicyRunner
from farm_core.control.runner_config import RunnerConfig, RunResult


def start_pose() -> np.ndarray:
    """The plant arm's start pose in the robot base (4x4, m): 0.5 m ahead, 0.3 m up, identity rotation."""
    T = np.eye(4)
    T[:3, 3] = (0.5, 0.0, 0.3)
    return T


def run_realtime_on_plant(
    policy: ChunkPolicy, layout: ActionLayout, duration_s: float
) -> tuple[RunResult, SpringPlant]:
    """Run ``policy`` in real time on a fresh plant rig (``farm`` observations, blank force images) with a
    prefetch margin that leaves slack for a loaded test machine; returns the result and the plant."""
    rig, plant = build_plant_rig(realtime=True, T_base_ee0=start_pose())
    rig.connect()
    plant.start_realtime()
    try:
        runner = PolicyRunner(
            rig,
            policy,
            layout,
            VariantObservationBuilder("farm", force_image_fn=lambda g: np.zeros((96, 96, 3), np.uint8)),
            config=RunnerConfig(prefetch_margin_steps=4),
        )
        return runner.run_realtime(duration_s=duration_s), plant
    finally:
        plant.stop()
        rig.disconnect()
