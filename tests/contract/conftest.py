"""Collects ``CASES`` from every ``cases_*.py`` module here and parametrises ``device_case`` with them.

A test marked ``@pytest.mark.kinds("gripper", ...)`` only runs over the cases of those kinds.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.contract.harness import DeviceCase, Harness


def _load_cases() -> list[DeviceCase]:
    cases: list[DeviceCase] = []
    for path in sorted(Path(__file__).parent.glob("cases_*.py")):
        module = importlib.import_module(f"tests.contract.{path.stem}")
        cases.extend(module.CASES)
    ids = [c.id for c in cases]
    if len(set(ids)) != len(ids):
        raise RuntimeError(f"contract case ids must be unique: {ids}")
    return cases


ALL_CASES = _load_cases()


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "kinds(*kinds): run a contract test only over cases of these kinds")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "device_case" not in metafunc.fixturenames:
        return
    marker = metafunc.definition.get_closest_marker("kinds")
    kinds = set(marker.args) if marker else None
    cases = [c for c in ALL_CASES if kinds is None or c.kind in kinds]
    metafunc.parametrize("device_case", cases, ids=[c.id for c in cases])


@pytest.fixture
def harness(device_case: DeviceCase) -> Iterator[Harness]:
    h = device_case.make()
    try:
        yield h
    finally:
        try:
            h.device.disconnect()
        finally:
            h.close()
