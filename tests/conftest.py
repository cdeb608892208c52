"""Shared test fixtures: paths to the shared GelSight fixtures, the databases, an artifacts folder, and the
recorded episode the emulated rig plays."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = Path(os.environ.get("FARM_SHARED_DIR", REPO_ROOT.parent / "shared"))
ARTIFACTS_DIR = Path(os.environ.get("FARM_TEST_ARTIFACTS", REPO_ROOT / "artifacts" / "tests"))


@pytest.fixture(scope="session")
def gelsight_fixtures() -> Path:
    """The folder of real GelSight Mini frames and the FEATS normalisation file."""
    path = SHARED_DIR / "fixtures" / "gelsight"
    if not path.is_dir():
        pytest.fail(f"shared fixtures not found at {path}; set FARM_SHARED_DIR")
    return path


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    """Where tests keep screenshots, plots and videos for a person to look at."""
    ARTIFACTS_DIR.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS_DIR


@pytest.fixture(scope="session")
def emulated_source_episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short recorded episode (simulated, 2 s) for the emulated rig's sensors to play; recording it is
    most of the emulated-rig tests' set-up time (rendering), so it holds no grasp."""
    from tests.emulated_rig import record_source_episode

    return record_source_episode(tmp_path_factory.mktemp("emulated-source"), seconds=2.0)
