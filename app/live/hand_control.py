"""Hand control in the live view: a transform gizmo, nudge buttons and width and force sliders that drive
the simulated rig's arm and, through the dual-mode controller stepped with the force estimate, its gripper.

The view commands the rig only while a person has switched hand control on, on a simulated rig, and the
runtime is idle or recording a person's episode (no scripted operator, no rollout, no e-stop).
"""

from __future__ import annotations

import contextlib
import threading

import numpy as np
import numpy.typing as npt
import viser

from app.live.config import LiveViewConfig
from app.live.poses import T_to_wxyz_pos, wxyz_pos_to_T
from app.live.runtime_view import RuntimeView
from farm_core.control.dual_mode import DualModeController
from farm_core.errors import FarmError
from farm_core.rig import Rig

#: runtime states in which hand control may command the rig
HAND_STATES = ("idle", "recording")
_OFF = "off: switch on to drag the gizmo in the 3D view"


class HandControl:
    """The "Hand control" GUI folder and the gizmo of one view, and the controller they drive.

    ``wake`` is set when the view's threads should look again (hand control switched on, new grip targets).
    """

    def __init__(
        self, server: viser.ViserServer, runtime: RuntimeView, config: LiveViewConfig, wake: threading.Event
    ) -> None:
        self.server = server
        self.runtime = runtime
        self.config = config
        self._wake = wake
        self._lock = threading.Lock()
        #: serialises the hand-control callbacks, which viser runs concurrently on its worker pool: each
        #: reads the controls and sends its command as one step, so an older gizmo pose or a stale toggle
        #: never lands after a newer one (re-entrant: switching the box off from inside runs the toggle)
        self._cmd_lock = threading.RLock()
        self._controller: DualModeController | None = None
        self._controller_rig: Rig | None = None
        gui = server.gui
        with gui.add_folder("Hand control (simulated rig)"):
            self._hand = gui.add_checkbox("move the gripper by hand", initial_value=False)
            self._nudge = gui.add_button_group(
                f"nudge ({config.nudge_step_m * 1000:g} mm)", options=("x-", "x+", "y-", "y+", "z-", "z+")
            )
            self._width = gui.add_slider(
                "target width (mm)", min=0.0, max=config.width_slider_max_mm, step=0.5, initial_value=80.0
            )
            self._force = gui.add_slider(
                "target force (N)", min=config.force_slider_min_n, max=0.0, step=0.1, initial_value=0.0
            )
            self._md = gui.add_markdown(_OFF)
        self._gizmo = server.scene.add_transform_controls("/hand/target", scale=0.12, visible=False)
        self._hand.on_update(lambda _: self._on_toggle())
        self._gizmo.on_update(lambda _: self._on_gizmo())
        self._nudge.on_click(lambda ev: self._on_nudge(str(ev.target.value)))
        self._width.on_update(lambda _: self._on_grip_targets())
        self._force.on_update(lambda _: self._on_grip_targets())

    @property
    def switched_on(self) -> bool:
        """Whether the checkbox is ticked (the session may still be setting up)."""
        return bool(self._hand.value)

    @property
    def active(self) -> bool:
        """Whether hand control is on: the checkbox is ticked and the session is set up (gizmo placed at the
        gripper, controller running); a browser shows the gizmo from then on."""
        with self._lock:
            ready = self._controller is not None
        return bool(self._hand.value) and ready

    @property
    def message(self) -> str:
        """What the folder says about hand control now."""
        return str(self._md.content)

    def control_ids(self) -> dict[str, str]:
        """Wire ids of the hand controls, as a browser addresses them: GUI uuids of ``hand`` (checkbox),
        ``nudge`` (button group), ``width_mm`` and ``force_n`` (sliders), and the scene name of ``gizmo``."""
        return {
            "hand": self._hand._impl.uuid,
            "nudge": self._nudge._impl.uuid,
            "width_mm": self._width._impl.uuid,
            "force_n": self._force._impl.uuid,
            "gizmo": self._gizmo.name,
        }

    def blocked_reason(self) -> str | None:
        """None when hand control may command the rig, else why it may not."""
        rig = self.runtime.rig
        if rig is None or rig.arm is None or rig.gripper is None:
            return "no arm/gripper on this rig"
        if not rig.is_sim:
            return "hand control drives the simulated rig only (on the real rig, move the hand-held gripper)"
        if not (rig.arm.connected and rig.gripper.connected):
            return "the rig is not connected"
        snap = self.runtime.snapshot()
        state = str(getattr(snap, "state", ""))
        if state not in HAND_STATES:
            return f"the rig is {state}" + (" (reset it first)" if state == "estopped" else "")
        if getattr(snap, "operator_running", False):
            return "the scripted expert is demonstrating"
        return None

    def set_off(self, message: str) -> None:
        """Switch hand control off, saying ``message``."""
        self._md.content = message
        if self._hand.value:
            self._hand.value = False  # type: ignore[misc]  # runs _on_toggle with False

    def step(self, rig: Rig, fz: float, t_ns: int) -> float:
        """Step the controller of ``rig`` with the normal force ``fz`` (N) of a frame captured at ``t_ns``;
        returns the target force (N; 0 without hand control on that rig)."""
        with self._lock:
            controller = self._controller if self._controller_rig is rig else None
        if controller is None or not self._hand.value:
            return 0.0
        try:
            status = controller.step(fz, t_ns=t_ns)
        except FarmError as err:  # the gripper went away: hand control ends, the images keep flowing
            self.set_off(f"hand control stopped: {err}")
            return 0.0
        return float(status.target_force_n or 0.0)

    def mode_text(self) -> str:
        """The status line of the gripper mode."""
        with self._lock:
            controller = self._controller
        if controller is not None and self._hand.value:
            st = controller.status()
            return (
                f"**gripper mode**: {st.mode} (hand control; estimate {st.force_filtered_n:.2f} N, "
                f"target {float(st.target_force_n or 0.0):.1f} N)"
            )
        return "**gripper mode**: - (no controller of this view running)"

    def on_client_gone(self) -> None:
        if self._hand.value and not self.server.get_clients():
            self.set_off("hand control switched off: the last browser left")

    def on_runtime_event(self, kind: str) -> None:
        if kind in ("estop", "state", "operator") and self._hand.value:
            # off the runtime's thread: blocked_reason takes a snapshot
            threading.Thread(target=self._check, name="live-hand-check", daemon=True).start()

    def _check(self) -> None:
        if self._hand.value and (reason := self.blocked_reason()) is not None:
            self.set_off(f"hand control stopped: {reason}")

    # -- the controls' callbacks ----------------------------------------------------------------------
    def _on_toggle(self) -> None:
        with self._cmd_lock:
            if self._hand.value:
                self._switch_on()
            else:
                self._switch_off()

    def _switch_off(self) -> None:
        self._gizmo.visible = False
        with self._lock:
            self._controller = None
            self._controller_rig = None
        if not str(self._md.content).startswith("hand control"):
            self._md.content = _OFF

    def _switch_on(self) -> None:
        reason = self.blocked_reason()
        rig = self.runtime.rig
        if reason is not None or rig is None or rig.arm is None or rig.gripper is None:
            self.set_off(f"hand control unavailable: {reason}")
            return
        try:
            wxyz, pos = T_to_wxyz_pos(rig.arm.current_pose())
        except FarmError as err:
            self.set_off(f"hand control unavailable: {err}")
            return
        if not self._hand.value:  # switched off again while the pose was read: that came later, it stands
            return
        self._gizmo.wxyz, self._gizmo.position = wxyz, pos
        self._gizmo.visible = True
        with contextlib.suppress(FarmError):
            self._width.value = round(2.0 * 1000.0 * rig.gripper.width(), 0) / 2.0  # type: ignore[misc]
        with self._lock:
            self._controller = DualModeController(rig.gripper)
            self._controller_rig = rig
        self._on_grip_targets()
        self._md.content = "on: drag the gizmo (or nudge); the sliders set the grip width and force"
        self._wake.set()

    def _send_arm_target(self, T: npt.NDArray[np.float64]) -> bool:
        rig = self.runtime.rig
        if not self.active or rig is None or rig.arm is None:
            return False
        if (reason := self.blocked_reason()) is not None:
            self.set_off(f"hand control stopped: {reason}")
            return False
        try:
            rig.arm.send_target(T)
        except FarmError as err:
            self._md.content = f"target refused: {err}"
            return False
        return True

    def _on_gizmo(self) -> None:
        with self._cmd_lock:  # the gizmo's pose as it is now, not as it was when the event came
            self._send_arm_target(wxyz_pos_to_T(self._gizmo.wxyz, self._gizmo.position))

    def _on_nudge(self, option: str) -> None:
        if len(option) != 2 or option[0] not in "xyz" or option[1] not in "+-":
            return
        with self._cmd_lock:  # two quick clicks make two steps
            if not self.active:
                return
            pos = np.array(self._gizmo.position, dtype=np.float64)
            pos["xyz".index(option[0])] += self.config.nudge_step_m * (1.0 if option[1] == "+" else -1.0)
            if self._send_arm_target(wxyz_pos_to_T(self._gizmo.wxyz, pos)):
                self._gizmo.position = pos

    def _on_grip_targets(self) -> None:
        with self._lock:
            controller = self._controller
        if controller is not None:
            controller.set_target(float(self._width.value) / 1000.0, float(self._force.value))
            self._wake.set()
