"""What evaluation reads from a policy checkpoint's ``config.json``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from farm_core.datasets.schema import IMAGE_SIZE, FeatureSpec, Variant, variant_schema


@dataclass(frozen=True)
class CheckpointInfo:
    """What evaluation needs from a checkpoint's ``config.json``."""

    path: Path
    variant: Variant
    n_obs_steps: int
    n_action_steps: int
    horizon: int
    dataset: Path | None
    features: dict[str, FeatureSpec]
    step: int
    #: what the checkpoint recorded about its demonstrations when it was shipped (``demo_context``'s
    #: ``recorded``: used where its dataset is not on this machine); None for a checkpoint never shipped
    demonstrations: dict[str, Any] | None = None

    @property
    def image_size(self) -> int:
        """Side (px) of the square image features the policy was trained on (the dataset's; 96 without images)."""
        sides = [int(f.shape[0]) for f in self.features.values() if f.kind == "image"]
        return sides[0] if sides else IMAGE_SIZE


def checkpoint_info(path: str | Path) -> CheckpointInfo:
    """Read a checkpoint folder (or a training output folder: its newest checkpoint)."""
    from farm_core.policy.checkpoint import read_config, resolve_checkpoint

    folder = resolve_checkpoint(path)
    pcfg, _, _, doc = read_config(folder)
    ds = doc.get("dataset")
    feats_doc = doc.get("dataset_features") or {}
    features = {k: FeatureSpec.from_dict(v) for k, v in feats_doc.items()} or dict(
        variant_schema(pcfg.variant).features
    )
    return CheckpointInfo(
        path=folder,
        variant=pcfg.variant,
        n_obs_steps=pcfg.n_obs_steps,
        n_action_steps=pcfg.n_action_steps,
        horizon=pcfg.horizon,
        dataset=Path(ds) if ds else None,
        features=features,
        step=int(doc.get("step", 0)),
        demonstrations=doc["demonstrations"] if isinstance(doc.get("demonstrations"), dict) else None,
    )
