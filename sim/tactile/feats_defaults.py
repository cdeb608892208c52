"""Seeds, sizes and file names of the sim-trained FEATS estimator's runs (:mod:`sim.tactile.feats_training`).

Kept apart from that module, which imports torch, so that ``farm force`` can show them as its defaults
without importing it.
"""

from __future__ import annotations

#: the generator seed of the held-out samples every trained estimator is scored on
EVAL_SEED = 12345
#: simulated presses the marker-shear gain is fitted on, and their seed (neither the training's nor EVAL_SEED)
DEFAULT_SHEAR_SAMPLES = 400
SHEAR_SEED = 999
#: the fewest simulated presses the marker-shear gain is fitted on (one gain: a few presses already fit it,
#: fewer leave it to the presses' noise)
MIN_SHEAR_SAMPLES = 10
#: what a training run writes into its output folder (weights, then their config with the normalisation and
#: stage)
TRAINED_FILES = ("sim_feats.safetensors", "sim_feats.json")
#: the input stages the estimator is trained with: "cell-aligned" (CellAlignedHighPass, the shipped
#: weights) or "highpass" (ContactHighPass, the layout of the first sim-trained weights)
INPUT_STAGES = ("cell-aligned", "highpass")
DEFAULT_INPUT_STAGE = "cell-aligned"
