"""The three FARM tasks in simulation (grape picking, plant insertion, screw tightening).

``make_task(name)`` builds a task; ``TaskEnv(task, EnvConfig(...))`` (:mod:`sim.tasks.env`) runs it on the
simulated rig in the Gymnasium style.
"""

from __future__ import annotations

from typing import Any

from farm_core.errors import ConfigurationError

TASK_NAMES: tuple[str, ...] = ("grape", "plant", "screw")


def make_task(name: str, **config: Any) -> Any:
    """The :class:`~sim.tasks.base.Task` called ``name``; ``config`` overrides fields of its config class."""
    if name == "grape":
        from sim.tasks.grape import GrapeConfig, GrapeTask

        return GrapeTask(GrapeConfig(**config))
    if name == "plant":
        from sim.tasks.plant import PlantConfig, PlantTask

        return PlantTask(PlantConfig(**config))
    if name == "screw":
        from sim.tasks.screw import ScrewConfig, ScrewTask

        return ScrewTask(ScrewConfig(**config))
    raise ConfigurationError(f"unknown task '{name}' (expected one of {', '.join(TASK_NAMES)})")
