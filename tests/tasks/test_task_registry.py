"""The one registry of simulated tasks (sim.tasks.registry) and the places that take their names from it."""

from __future__ import annotations

from typing import get_args

import pytest

from farm_core.errors import ConfigurationError
from sim.tasks.registry import EXPERT_POLICIES, TASK_NAMES, TASKS, TaskName, make_expert, make_task, task_entry


def test_the_paper_tasks_of_farm_core_are_the_registered_ones() -> None:
    # farm_core cannot import sim: its experiment keeps the paper's task names, checked here against sim's
    from farm_core.eval.experiment import TASKS as PAPER_TASKS

    assert PAPER_TASKS == TASK_NAMES == get_args(TaskName) == tuple(TASKS)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_each_entry_builds_its_task_and_expert(name: str) -> None:
    entry = task_entry(name)
    kind = entry.kind()
    assert kind.task.name == name and kind.expert.task_name == name
    assert isinstance(make_task(name), kind.task)
    assert make_task(name, max_duration_s=3.0).config.max_duration_s == 3.0
    expert = make_expert(name, binary=True)
    assert isinstance(expert, kind.expert) and expert.name == "expert-binary"
    assert entry.description


def test_unknown_task_names_the_known_ones() -> None:
    with pytest.raises(ConfigurationError, match="plant, grape, screw"):
        task_entry("juggle")


def test_api_schema_takes_the_names_from_the_registry() -> None:
    from app.api.schemas import PolicyName, RunIn, SessionIn

    for model in (SessionIn, RunIn):
        assert tuple(model.model_json_schema()["properties"]["task"]["enum"]) == TASK_NAMES
    assert get_args(PolicyName) == ("checkpoint", *EXPERT_POLICIES)
