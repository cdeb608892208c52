"""Rig description (TOML), driver registry, and the Rig that holds one device of each kind."""

from farm_core.rig.capabilities import EmergencyStop, ScenePoses, ScenePoseSource
from farm_core.rig.config import DeviceConfig, RigConfig, load_rig_config
from farm_core.rig.rig import Rig, build_rig

__all__ = [
    "DeviceConfig",
    "EmergencyStop",
    "Rig",
    "RigConfig",
    "ScenePoseSource",
    "ScenePoses",
    "build_rig",
    "load_rig_config",
]
