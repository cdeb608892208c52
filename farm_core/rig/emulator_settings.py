"""The ``[emulators]`` table of a rig file: run every real driver against an emulator of its device.

A hardware rig file with this table is an emulated rig (``rigs/emulated.toml``): the command that uses the
rig starts the emulators, points each driver at its own (see :mod:`farm_core.rig.emulated`), and stops
them when it ends. Paths are taken as given (relative ones from the current directory).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from farm_core.errors import ConfigurationError


class EmulatorSettings(BaseModel):
    """What the emulators play and where they listen.

    ``episode``: a recorded episode folder whose wrist camera, tactile and pose streams the sensors play
    (None: the command provides one; ``farm serve`` records a scripted demonstration in simulation once).
    ``media_dir``: where the playback files of the episode are written (None: the command's choice).
    ``max_playback_s``: seconds of the episode played, in a loop. ``arm_host``: the loopback address
    franky-sim serves FCI on (None: a free one of 127.0.0.100 .. 127.0.0.199). ``arm_table_z_m``: a
    virtual table at this height (robot base frame, m) that pushes back on the TCP, so force reactions
    can fire (None: no table). ``gripper_initial_ticks``: the motor's position at power-up.
    ``startup_timeout_s``: how long each emulator may take to come up.
    """

    model_config = ConfigDict(extra="forbid")

    episode: str | None = None
    media_dir: str | None = None
    max_playback_s: float | None = Field(default=10.0, gt=0.0)
    arm_host: str | None = Field(default=None, pattern=r"^127\.\d{1,3}\.\d{1,3}\.\d{1,3}$")
    arm_table_z_m: float | None = None
    gripper_initial_ticks: int = Field(default=700, ge=0, le=4095)
    rigid_body_id: int = Field(default=1, ge=0)
    startup_timeout_s: float = Field(default=120.0, gt=0.0)


def parse_emulator_settings(table: dict[str, Any], source: str = "<rig>") -> EmulatorSettings:
    """Validate an ``[emulators]`` table; raises ConfigurationError naming each bad field."""
    from farm_core.rig.config import format_validation_error

    try:
        return EmulatorSettings.model_validate(table)
    except ValidationError as err:
        raise ConfigurationError(format_validation_error(f"{source}: emulators.", err)) from err
