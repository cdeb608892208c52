"""Where the FEATS weights shipped with the package live (importing this loads no torch)."""

from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
#: the sim-trained estimator shipped with the repository (``farm force train`` reproduces it)
SIM_WEIGHTS = WEIGHTS_DIR / "sim_feats.safetensors"
