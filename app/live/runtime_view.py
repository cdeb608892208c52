"""What the live view sees of the lab runtime (:class:`RuntimeView`), and a bare rig seen as one."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from farm_core.rig import Rig


class RuntimeView(Protocol):
    """What the live view needs of the lab runtime (``app.services.rig_runtime.RigRuntime`` has it).

    Optional, used when present: ``subscribe(listener) -> unsubscribe`` (runtime events, see
    ``RigRuntime.subscribe``) and ``active_rig() -> Rig | None``, the rig the current activity drives when
    that is not ``rig`` (a scripted expert's or a rollout's own simulated task world); the view then shows
    that rig while the activity lasts.
    """

    rig: Rig | None

    def snapshot(self) -> Any: ...


@dataclass(frozen=True)
class IdleSnapshot:
    """The runtime snapshot of :class:`RigOnlyRuntime`."""

    state: str = "idle"
    message: str | None = None
    operator_running: bool = False


class RigOnlyRuntime:
    """A bare rig seen as an idle lab runtime: the live view of a rig without the lab (``farm bench
    stream``, a rig on a workbench; None: no rig yet)."""

    def __init__(self, rig: Rig | None) -> None:
        self.rig: Rig | None = rig

    def snapshot(self) -> IdleSnapshot:
        return IdleSnapshot()
