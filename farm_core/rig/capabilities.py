"""Typed capabilities a rig may have besides its five devices.

A rig carries each as an optional attribute of :class:`farm_core.rig.Rig` (None: the rig has none), so
that the layers above ask for what they need instead of reaching into an implementation object:

* :class:`EmergencyStop` (``Rig.estop``): make the rig safe at once, from any thread, without waiting for
  a lock a driver or a physics step holds. The lab runtime calls it first on an e-stop, before it turns the
  gripper torque off and stops the arm through the devices (which may wait).
* :class:`ScenePoseSource` (``Rig.scene``): the poses of the bodies of the rig's scene, for a 3D view.
  The simulation implements it (``sim.scene_poses``); a motion-capture system could (its rigid bodies).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from farm_core.devices.samples import FloatArray


class EmergencyStop(Protocol):
    """Stops the rig now (see the module docstring)."""

    def emergency_stop(self) -> None:
        """Torque off and motion held, without blocking; safe from any thread."""
        ...


@dataclass(frozen=True)
class ScenePoses:
    """The scene's body poses at one instant, world frame: ``positions_m`` (n x 3, m) and ``wxyz`` (n x 4,
    unit quaternions), body i of the scene model in row i; ``target`` the commanded end-effector pose
    (4x4, m) where the source knows one."""

    positions_m: FloatArray
    wxyz: FloatArray
    target: FloatArray | None = None


class ScenePoseSource(Protocol):
    """Where a 3D view gets the scene it draws and the poses that move it."""

    @property
    def scene_model(self) -> object:
        """What the poses move, constant while the source lives (the simulation's MuJoCo model)."""
        ...

    def read_scene_poses(self, timeout_s: float) -> ScenePoses | None:
        """The poses now; None when they cannot be read within ``timeout_s`` (the view skips an update)."""
        ...
