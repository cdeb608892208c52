"""The Rig: one device of each kind, connected and disconnected together."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from farm_core.clock import Clock, MonotonicClock
from farm_core.devices.base import Device
from farm_core.devices.interfaces import Arm, Camera, Gripper, PoseTracker, TactileSensor
from farm_core.errors import ConfigurationError
from farm_core.rig.capabilities import EmergencyStop, ScenePoseSource
from farm_core.rig.config import RigConfig, load_rig_config
from farm_core.rig.registry import SIM_RIG_FACTORY, driver_factory, resolve


@dataclass
class Rig:
    """The devices of one rig. Any device may be absent (a recording rig has no arm, say).

    ``estop`` and ``scene`` are the rig's typed capabilities (:mod:`farm_core.rig.capabilities`; None: it
    has none). An implementation adds what only it has in a subclass (the simulated world of
    ``sim.rig.SimRig``); code above it asks for a capability instead.
    """

    name: str
    clock: Clock = field(default_factory=MonotonicClock)
    camera: Camera | None = None
    tactile: TactileSensor | None = None
    pose: PoseTracker | None = None
    gripper: Gripper | None = None
    arm: Arm | None = None
    is_sim: bool = False
    estop: EmergencyStop | None = None
    scene: ScenePoseSource | None = None
    #: the rig file it was built from (its ``[safety]`` and ``[deployment]`` tables); None when built by hand
    config: RigConfig | None = None

    def devices(self) -> dict[str, Device[Any]]:
        """The present devices by kind."""
        out: dict[str, Device[Any]] = {}
        for kind in ("camera", "tactile", "pose", "gripper", "arm"):
            dev = getattr(self, kind)
            if dev is not None:
                out[kind] = dev
        return out

    def connect(self) -> None:
        """Connect every device; on failure, disconnect those already connected and re-raise."""
        done: list[Device[Any]] = []
        try:
            for dev in self.devices().values():
                dev.connect()
                done.append(dev)
        except Exception:
            for dev in reversed(done):
                with contextlib.suppress(Exception):
                    dev.disconnect()
            raise

    def disconnect(self) -> None:
        """Disconnect every device (errors are collected; the first is re-raised after all tried)."""
        first: Exception | None = None
        for dev in reversed(list(self.devices().values())):
            try:
                dev.disconnect()
            except Exception as err:
                first = first or err
        if first is not None:
            raise first

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.disconnect()


def build_rig(spec: str | Path | RigConfig) -> Rig:
    """Build (not connect) the rig named by ``spec``: ``"sim"``, a TOML path, or a parsed RigConfig."""
    cfg = spec if isinstance(spec, RigConfig) else load_rig_config(spec)
    if cfg.kind == "sim":
        factory = resolve(SIM_RIG_FACTORY)
        rig = factory(cfg.name, cfg.sim)
        if not isinstance(rig, Rig):
            raise ConfigurationError(f"{SIM_RIG_FACTORY} returned {type(rig).__name__}, not a Rig")
        return rig
    if cfg.emulators is not None:
        # its devices' connection settings exist only once the emulators run
        raise ConfigurationError(
            f"rig '{cfg.name}' runs on emulators: start them first (farm_core.rig.emulated.EmulatedHardware, as "
            "farm serve, farm doctor and farm record do) and build the rig it gives back (rig_config())"
        )
    rig = Rig(name=cfg.name, config=cfg)
    for kind, dcfg in cfg.devices.items():
        factory = driver_factory(kind, dcfg.driver)
        setattr(rig, kind, factory(f"{cfg.name}.{kind}", dcfg.settings()))
    return rig
