"""The export loads in the lerobot package itself (a separate environment; slow, opt-in).

Set FARM_LEROBOT_PYTHON to the python of an environment with lerobot (see
farm_core/datasets/lerobot_verify.py for how to make one).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from farm_core.datasets.lerobot_export import export_lerobot, verify_with_lerobot
from farm_core.datasets.schema import variant_schema
from farm_core.datasets.store import write_dataset

LEROBOT_PYTHON = os.environ.get("FARM_LEROBOT_PYTHON")


@pytest.mark.slow
@pytest.mark.skipif(not LEROBOT_PYTHON, reason="FARM_LEROBOT_PYTHON (an environment with lerobot) is not set")
def test_export_loads_in_lerobot(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    schema = variant_schema("farm")
    eps: list[dict[str, np.ndarray]] = []
    for n in (20, 12):
        state = rng.normal(size=(n, 11)).astype(np.float32)
        eps.append(
            {
                "observation.image": rng.integers(0, 256, (n, 96, 96, 3), dtype=np.uint8),
                "observation.force_image": rng.integers(0, 256, (n, 96, 96, 3), dtype=np.uint8),
                "observation.state": state,
                "action": np.roll(state, -1, axis=0),
            }
        )
    write_dataset(tmp_path / "ds", "farm", schema.features, eps, task="plant")
    export_lerobot(tmp_path / "ds", tmp_path / "lr")
    assert LEROBOT_PYTHON is not None
    got = verify_with_lerobot(tmp_path / "lr", LEROBOT_PYTHON)
    assert got["lerobot_codebase_version"] == "v3.0"
    assert got["frames"] == 32 and got["episodes"] == 2 and got["task"] == "plant"
    assert got["frame_shapes"]["observation.image"] == [3, 96, 96]
    assert got["window_shapes"]["action"] == [32, 11] and got["window_shapes"]["observation.state"] == [2, 11]
    assert got["last_action_is_pad"][-1] is True and got["last_action_is_pad"][1] is False
