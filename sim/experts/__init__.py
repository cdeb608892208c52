"""Scripted experts for the simulated FARM tasks (see :mod:`sim.experts.base`); each task's expert is
registered with it in :mod:`sim.tasks.registry`."""

from __future__ import annotations

from sim.tasks.registry import EXPERT_POLICIES, make_expert

#: the policy names of the scripted experts (``farm sim run --policy``, the lab's deployment runs)
POLICIES = EXPERT_POLICIES

__all__ = ["POLICIES", "make_expert"]
