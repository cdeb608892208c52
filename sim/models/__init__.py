"""MJCF models of the simulated FARM rig, generated in Python (see :mod:`sim.models.umi`)."""

from sim.models.umi import (
    GripperModelConfig,
    SceneFragment,
    build_model,
    build_scene_xml,
)

__all__ = ["GripperModelConfig", "SceneFragment", "build_model", "build_scene_xml"]
