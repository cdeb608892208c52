"""The rig file: one TOML naming a driver and its settings for each device.

Example (hardware)::

    name = "fr3-lab"
    kind = "hardware"

    [devices.camera]
    driver = "realsense"
    serial = "130322270000"

    [devices.gripper]
    driver = "dynamixel"
    port = "/dev/ttyUSB0"

``kind = "sim"`` builds the whole simulated rig from ``[sim]`` settings instead; ``sim`` (no file) is the
built-in simulated rig. A hardware rig with an ``[emulators]`` table runs its real drivers against
emulators (:mod:`farm_core.rig.emulator_settings`); ``emulated`` names the repository's
``rigs/emulated.toml``. The ``[safety]`` and ``[deployment]`` tables say how a policy is deployed on a
hardware rig (:mod:`farm_core.control.deployment_settings`). Unknown or invalid fields raise
:class:`ConfigurationError` naming the field.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from farm_core.errors import ConfigurationError

DEVICE_KINDS = ("camera", "tactile", "pose", "gripper", "arm")

#: the repository's rig files
RIGS_DIR = Path(__file__).resolve().parents[2] / "rigs"
#: rig names that stand for a rig file of the repository
BUILTIN_RIG_FILES = {"emulated": RIGS_DIR / "emulated.toml"}


class DeviceConfig(BaseModel):
    """One device: ``driver`` (a registry alias or ``module:Class``) and its driver-specific settings.

    The settings are validated by the driver's own settings model when the rig is built.
    """

    model_config = ConfigDict(extra="allow")

    driver: str

    def settings(self) -> dict[str, Any]:
        """The driver settings (every field but ``driver``)."""
        return dict(self.model_extra or {})


class RigConfig(BaseModel):
    """A whole rig."""

    model_config = ConfigDict(extra="forbid")

    name: str = "sim"
    kind: Literal["sim", "hardware"] = "sim"
    sim: dict[str, Any] = Field(default_factory=dict)
    devices: dict[str, DeviceConfig] = Field(default_factory=dict)
    emulators: dict[str, Any] | None = None
    #: deploying a policy on a hardware rig (:mod:`farm_core.control.deployment_settings`)
    safety: dict[str, Any] | None = None
    deployment: dict[str, Any] | None = None

    def model_post_init(self, __context: Any) -> None:
        for key in self.devices:
            if key not in DEVICE_KINDS:
                raise ConfigurationError(
                    f"rig '{self.name}': unknown device 'devices.{key}' (expected one of {', '.join(DEVICE_KINDS)})"
                )
        if self.kind == "hardware" and not self.devices:
            raise ConfigurationError(f"rig '{self.name}': kind = 'hardware' needs at least one [devices.*] table")
        if self.emulators is not None:
            if self.kind != "hardware":
                raise ConfigurationError(f"rig '{self.name}': [emulators] belongs to a kind = 'hardware' rig")
            from farm_core.rig.emulator_settings import parse_emulator_settings

            parse_emulator_settings(self.emulators, f"rig '{self.name}'")
        if self.safety is not None or self.deployment is not None:
            from farm_core.control.deployment_settings import parse_deployment, parse_safety

            parse_safety(self.safety, f"rig '{self.name}'")
            parse_deployment(self.deployment, f"rig '{self.name}'")


def format_validation_error(prefix: str, err: ValidationError) -> str:
    """One line per failing field, each naming the field by its dotted path."""
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(root)"
        parts.append(f"{prefix}{loc}: {e['msg']}")
    return "; ".join(parts)


def parse_rig_config(data: dict[str, Any], source: str = "<rig>") -> RigConfig:
    """Validate a parsed rig mapping; raises ConfigurationError naming each bad field."""
    try:
        return RigConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigurationError(f"{source}: {format_validation_error('', err)}") from err


def load_rig_config(spec: str | Path) -> RigConfig:
    """Load ``spec``: ``"sim"`` for the built-in simulated rig, a name of :data:`BUILTIN_RIG_FILES`
    (``"emulated"``), or a path to a TOML rig file."""
    if str(spec) == "sim":
        return RigConfig(name="sim", kind="sim")
    path = BUILTIN_RIG_FILES.get(str(spec), Path(spec))
    if not path.is_file():
        raise ConfigurationError(
            f"rig file '{path}' does not exist (use 'sim' for the simulated rig, 'emulated' for the emulated one)"
        )
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigurationError(f"rig file '{path}' is not valid TOML: {err}") from err
    return parse_rig_config(data, str(path))
