"""Load an exported dataset with the ``lerobot`` package itself (run by another interpreter).

This file is a standalone script: it imports nothing from FARM, only ``lerobot``, so that it runs in a
separate environment where lerobot is installed. ``farm dataset export-lerobot --verify-with PYTHON``
runs it as ``PYTHON lerobot_verify.py ROOT [VIDEO_BACKEND]`` and reads one JSON line.

A working environment on Python 3.11 (lerobot >= 0.5 needs 3.12; 0.4.x already reads and writes
LeRobotDataset v3.0), reusing the project's torch::

    python3.11 -m venv /tmp/lerobot-env
    echo "$PWD/.venv/lib/python3.11/site-packages" > /tmp/lerobot-env/lib/python3.11/site-packages/farm.pth
    /tmp/lerobot-env/bin/pip install --no-deps lerobot==0.4.4 "accelerate>=1.10,<2" torchcodec
    /tmp/lerobot-env/bin/pip install "datasets>=4,<5" "huggingface-hub>=0.34.2,<0.36" "av>=15,<16" \\
        jsonlines draccus==0.10.0 "deepdiff>=7,<9" termcolor einops

The check loads the dataset, reads a frame, and reads a windowed sample (observations at -1 and 0 frames,
32 actions from -1) the way LeRobot's diffusion policy does, and reports shapes and padding.
"""

from __future__ import annotations

import json
import sys
from typing import Any


def check(root: str, backend: str = "torchcodec") -> dict[str, Any]:
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset

    ds = LeRobotDataset("local/farm-export", root=root, video_backend=backend)
    fps = float(ds.fps)
    frame = ds[min(5, len(ds) - 1)]
    obs_keys = [k for k in ds.meta.features if k.startswith("observation.")]
    delta = {k: [-1 / fps, 0.0] for k in obs_keys}
    delta["action"] = [i / fps for i in range(-1, 31)]
    windowed = LeRobotDataset("local/farm-export", root=root, video_backend=backend, delta_timestamps=delta)
    last = windowed[len(windowed) - 1]
    return {
        "lerobot_codebase_version": CODEBASE_VERSION,
        "frames": len(ds),
        "episodes": ds.num_episodes,
        "fps": fps,
        "task": frame.get("task"),
        "frame_shapes": {k: list(v.shape) for k, v in frame.items() if hasattr(v, "shape")},
        "window_shapes": {k: list(last[k].shape) for k in [*obs_keys, "action", "action_is_pad"]},
        "last_action_is_pad": [bool(x) for x in last["action_is_pad"].tolist()],
        "stats_keys": sorted(ds.meta.stats.keys()),
    }


if __name__ == "__main__":
    result = check(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else "torchcodec")
    sys.stdout.write(json.dumps(result) + "\n")
