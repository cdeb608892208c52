"""The one registry of the simulated FARM tasks: name -> task class, its config class, scripted expert.

Every list of task names in the project comes from here: ``farm sim run``/``farm record``/``farm eval``
offer :data:`TASK_NAMES`, the API's request models take :data:`TaskName` (so the OpenAPI schema, and the
dashboard's generated TypeScript types, carry the same names), and the lab seeds its task table with each
entry's :attr:`TaskEntry.description`. ``farm_core.eval.experiment.TASKS`` (the paper's tasks, which
farm_core cannot import from here) is checked against this registry by a test.

The classes load on first use (:meth:`TaskEntry.kind`), so that naming a task does not import MuJoCo.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, get_args

from farm_core.errors import ConfigurationError

if TYPE_CHECKING:
    from sim.experts.base import Expert
    from sim.tasks.base import SimTask

#: the task names, in the paper's order (plant insertion, grape picking, screw tightening)
TaskName = Literal["plant", "grape", "screw"]
#: the scripted policies every task has: the expert by feel, and the same motion with a binary gripper
ExpertPolicy = Literal["expert", "expert-binary"]
EXPERT_POLICIES: tuple[ExpertPolicy, ...] = get_args(ExpertPolicy)


@dataclass(frozen=True)
class TaskKind:
    """The classes of one task: the task, its scripted expert, and ``build(**config)`` (an instance of the
    task, ``config`` overriding fields of its config class)."""

    task: type[SimTask]
    expert: type[Expert]
    build: Callable[..., SimTask]


@dataclass(frozen=True)
class TaskEntry:
    """One registered task: its name, a sentence saying what it is, and its classes (loaded when asked)."""

    name: TaskName
    description: str
    load: Callable[[], TaskKind]

    def kind(self) -> TaskKind:
        kind = self.load()
        if kind.task.name != self.name or kind.expert.task_name != self.name:
            raise RuntimeError(f"task '{self.name}' is registered with {kind.task.__name__}, {kind.expert.__name__}")
        return kind

    def make_task(self, **config: Any) -> SimTask:
        """A task instance; ``config`` overrides fields of its config class."""
        return self.kind().build(**config)

    def make_expert(self, binary: bool = False) -> Expert:
        """The scripted expert (``binary``: the vision-only gripper, fully open or closed)."""
        return self.kind().expert(binary=binary)


def _plant() -> TaskKind:
    from sim.experts.plant import PlantExpert
    from sim.tasks.plant import PlantConfig, PlantTask

    return TaskKind(PlantTask, PlantExpert, lambda **config: PlantTask(PlantConfig(**config)))


def _grape() -> TaskKind:
    from sim.experts.grape import GrapeExpert
    from sim.tasks.grape import GrapeConfig, GrapeTask

    return TaskKind(GrapeTask, GrapeExpert, lambda **config: GrapeTask(GrapeConfig(**config)))


def _screw() -> TaskKind:
    from sim.experts.screw import ScrewExpert
    from sim.tasks.screw import ScrewConfig, ScrewTask

    return TaskKind(ScrewTask, ScrewExpert, lambda **config: ScrewTask(ScrewConfig(**config)))


TASKS: Mapping[TaskName, TaskEntry] = {
    "plant": TaskEntry("plant", "insert a plastic plant into a pot of soil (high grip force against the soil)", _plant),
    "grape": TaskEntry("grape", "pick a grape off a toothpick without crushing it", _grape),
    "screw": TaskEntry("screw", "tighten a screw with an Allen key until it is noticeably tight", _screw),
}
TASK_NAMES: tuple[TaskName, ...] = tuple(TASKS)

if get_args(TaskName) != TASK_NAMES:  # the Literal and the table are written side by side; keep them one list
    raise RuntimeError(f"sim.tasks.registry: TaskName {get_args(TaskName)} and TASKS {TASK_NAMES} differ")


def task_entry(name: str) -> TaskEntry:
    """The registered task called ``name``; :class:`ConfigurationError` names the known ones otherwise."""
    for entry in TASKS.values():
        if entry.name == name:
            return entry
    raise ConfigurationError(f"unknown task '{name}' (expected one of {', '.join(TASK_NAMES)})")


def make_task(name: str, **config: Any) -> SimTask:
    """The :class:`~sim.tasks.base.SimTask` called ``name``; ``config`` overrides fields of its config class."""
    return task_entry(name).make_task(**config)


def make_expert(task: str, binary: bool = False) -> Expert:
    """The scripted :class:`~sim.experts.base.Expert` for ``task`` (``binary``: the vision-only gripper)."""
    return task_entry(task).make_expert(binary)
