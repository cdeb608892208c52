"""The three FARM tasks in simulation (grape picking, plant insertion, screw tightening).

:mod:`sim.tasks.registry` lists them (``TASK_NAMES``) and builds them (``make_task(name)``);
``TaskEnv(task, EnvConfig(...))`` (:mod:`sim.tasks.env`) runs one on the simulated rig in the Gymnasium style.
"""

from __future__ import annotations

from sim.tasks.registry import TASK_NAMES, TASKS, TaskName, make_task, task_entry

__all__ = ["TASKS", "TASK_NAMES", "TaskName", "make_task", "task_entry"]
