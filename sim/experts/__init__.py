"""Scripted experts for the simulated FARM tasks (see :mod:`sim.experts.base`)."""

from __future__ import annotations

from typing import Any

from farm_core.errors import ConfigurationError

POLICIES: tuple[str, ...] = ("expert", "expert-binary")


def make_expert(task: str, binary: bool = False) -> Any:
    """The scripted :class:`~sim.experts.base.Expert` for ``task`` (``binary``: the vision-only gripper)."""
    if task == "grape":
        from sim.experts.grape import GrapeExpert

        return GrapeExpert(binary=binary)
    if task == "plant":
        from sim.experts.plant import PlantExpert

        return PlantExpert(binary=binary)
    if task == "screw":
        from sim.experts.screw import ScrewExpert

        return ScrewExpert(binary=binary)
    raise ConfigurationError(f"no scripted expert for task '{task}' (tasks: grape, plant, screw)")
