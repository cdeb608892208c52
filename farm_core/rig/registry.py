"""Driver aliases -> import paths. farm_core never imports ``sim`` statically; it is loaded by path."""

from __future__ import annotations

import importlib
from typing import Any

from farm_core.errors import ConfigurationError

#: alias -> "module:factory". A factory takes ``(name: str, settings: dict)`` and returns a Device; it
#: validates ``settings`` with its own pydantic model (extra fields forbidden).
DEVICE_DRIVERS: dict[str, dict[str, str]] = {
    "camera": {"realsense": "farm_core.devices.realsense:RealSenseCamera.from_settings"},
    "tactile": {"gelsight_mini": "farm_core.devices.gelsight:GelSightMini.from_settings"},
    "pose": {"optitrack": "farm_core.devices.optitrack:OptiTrackPose.from_settings"},
    "gripper": {"dynamixel": "farm_core.devices.dynamixel:DynamixelGripper.from_settings"},
    "arm": {"franky": "farm_core.devices.franka:FrankyArm.from_settings"},
}

#: builds a whole simulated rig from the ``[sim]`` table: ``(name, settings) -> Rig``
SIM_RIG_FACTORY = "sim.rig:build_sim_rig"


def resolve(path: str) -> Any:
    """Import ``module:attr.attr`` and return the attribute."""
    module_name, _, attr = path.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as err:
        raise ConfigurationError(f"cannot import driver module '{module_name}': {err}") from err
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as err:
            raise ConfigurationError(f"driver '{path}': '{module_name}' has no '{attr}'") from err
    return obj


def driver_factory(kind: str, driver: str) -> Any:
    """The factory for device ``kind`` with ``driver`` (an alias or an explicit ``module:attr``)."""
    if ":" in driver:
        return resolve(driver)
    aliases = DEVICE_DRIVERS.get(kind, {})
    if driver not in aliases:
        known = ", ".join(sorted(aliases)) or "none"
        raise ConfigurationError(f"devices.{kind}.driver: unknown driver '{driver}' (known: {known})")
    return resolve(aliases[driver])
