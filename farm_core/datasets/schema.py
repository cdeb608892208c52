"""The training-dataset contract shared by the dataset builder and the policy.

A dataset directory holds a zarr v3 store ``dataset.zarr`` laid out like the diffusion_policy replay
buffer::

    data/<feature>        one array per feature, first axis = synchronised step (all episodes concatenated)
    meta/episode_ends     int64 (E,), exclusive end index of each episode
    attrs                 {"variant", "features": {name: FeatureSpec as dict}, "stats": {name: Stats},
                           "sync": {...sync parameters...}, "task", "source_episodes": [...]}

Feature names follow LeRobot: ``observation.image`` (wrist RGB), ``observation.force_image`` (FEATS force
channels as an image), ``observation.tactile_image`` (raw GelSight), ``observation.state``, ``action``.
Images are stored HxWx3 uint8; the policy converts to CxHxW float. The action at step t is the
synchronised state at step t+1 (the last step repeats itself).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from farm_core.errors import ConfigurationError

Variant = Literal["farm", "force-aware", "tactile-aware", "vision-only"]
VARIANTS: tuple[Variant, ...] = ("farm", "force-aware", "tactile-aware", "vision-only")

IMAGE_SIZE = 96
IMAGE = "observation.image"
FORCE_IMAGE = "observation.force_image"
TACTILE_IMAGE = "observation.tactile_image"
STATE = "observation.state"
ACTION = "action"

#: state/action component names in order (pose = position 3 + 6D rotation, first two rotation columns)
POSE_NAMES = ("x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21")
STATE_NAMES: dict[Variant, tuple[str, ...]] = {
    "farm": ("force_z", "width", *POSE_NAMES),
    "force-aware": ("force_z", "width", *POSE_NAMES),
    "tactile-aware": ("width", *POSE_NAMES),
    "vision-only": ("gripper_closed", *POSE_NAMES),
}
ACTION_NAMES: dict[Variant, tuple[str, ...]] = {
    "farm": (*POSE_NAMES, "width", "force_z"),
    "force-aware": (*POSE_NAMES, "width", "force_z"),
    "tactile-aware": (*POSE_NAMES, "width"),
    "vision-only": (*POSE_NAMES, "gripper_closed"),
}
IMAGE_FEATURES: dict[Variant, tuple[str, ...]] = {
    "farm": (IMAGE, FORCE_IMAGE),
    "force-aware": (IMAGE,),
    "tactile-aware": (IMAGE, TACTILE_IMAGE),
    "vision-only": (IMAGE,),
}


@dataclass(frozen=True)
class FeatureSpec:
    """One feature: ``kind`` image (HxWx3 uint8) or vector (D float32), with component names."""

    name: str
    kind: Literal["image", "vector"]
    shape: tuple[int, ...]
    names: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["shape"] = list(self.shape)
        d["names"] = list(self.names)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureSpec:
        return cls(d["name"], d["kind"], tuple(d["shape"]), tuple(d.get("names", ())))


@dataclass(frozen=True)
class Stats:
    """Per-component statistics of a feature (images: per channel, in [0, 1] units)."""

    min: list[float]
    max: list[float]
    mean: list[float]
    std: list[float]


@dataclass(frozen=True)
class VariantSchema:
    variant: Variant
    features: dict[str, FeatureSpec] = field(default_factory=dict)


def check_variant(variant: str) -> Variant:
    if variant not in VARIANTS:
        raise ConfigurationError(f"unknown variant '{variant}' (expected one of {', '.join(VARIANTS)})")
    return variant


def variant_schema(variant: str) -> VariantSchema:
    """The features a dataset of ``variant`` holds."""
    v = check_variant(variant)
    feats: dict[str, FeatureSpec] = {}
    for name in IMAGE_FEATURES[v]:
        feats[name] = FeatureSpec(name, "image", (IMAGE_SIZE, IMAGE_SIZE, 3))
    feats[STATE] = FeatureSpec(STATE, "vector", (len(STATE_NAMES[v]),), STATE_NAMES[v])
    feats[ACTION] = FeatureSpec(ACTION, "vector", (len(ACTION_NAMES[v]),), ACTION_NAMES[v])
    return VariantSchema(v, feats)
