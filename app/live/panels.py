"""The live view's text and plot panels: the status lines (rig state, gripper mode, force source) and the
grip force and width over the last ``plot_window_s``."""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import numpy as np
import viser

from app.live.config import LiveViewConfig


class StatusPanel:
    """Three markdown lines at the top of the GUI."""

    def __init__(self, gui: viser.GuiApi, force_detail: str) -> None:
        self._state_md = gui.add_markdown("**rig**: starting")
        self._mode_md = gui.add_markdown("**gripper mode**: -")
        self._force_md = gui.add_markdown(f"**force**: {force_detail}")

    def update(self, snapshot: Any, mode_text: str, force_text: str) -> None:
        """Show the runtime ``snapshot``'s state, the gripper ``mode_text`` and the ``force_text``."""
        state = getattr(snapshot, "state", "?")
        message = getattr(snapshot, "message", None) or ""
        expert = ""
        if getattr(snapshot, "operator_running", False):
            expert = " · scripted expert demonstrating (in its own task world)"
        self._state_md.content = f"**rig**: {state} {message}{expert}"
        self._mode_md.content = mode_text
        self._force_md.content = force_text


class ForcePlot:
    """Target force, estimated force (N) and gripper width (mm) against time (s since the view started)."""

    def __init__(self, gui: viser.GuiApi, config: LiveViewConfig) -> None:
        self.config = config
        self._lock = threading.Lock()
        self._rows: deque[tuple[float, float, float, float]] = deque()
        self._t0 = time.monotonic()
        with gui.add_folder("Grip force and width"):
            empty = np.zeros(1)
            self._uplot = gui.add_uplot(
                data=(empty, empty, empty, empty),
                series=(
                    viser.uplot.Series(label="t (s)"),
                    viser.uplot.Series(label="target force (N)", stroke="red", width=2, scale="N"),
                    viser.uplot.Series(label="estimated force (N)", stroke="blue", width=2, scale="N"),
                    viser.uplot.Series(label="width (mm)", stroke="green", width=2, scale="mm"),
                ),
                scales={
                    "x": viser.uplot.Scale(time=False, auto=True),
                    "N": viser.uplot.Scale(auto=True),
                    "mm": viser.uplot.Scale(auto=True),
                },
                axes=(
                    viser.uplot.Axis(),
                    viser.uplot.Axis(scale="N", label="force (N)"),
                    viser.uplot.Axis(scale="mm", side=1, label="width (mm)"),
                ),
                aspect=1.6,
            )

    def append(self, target_force_n: float, force_n: float, width_mm: float) -> None:
        """Add a row now; rows older than ``plot_window_s`` go."""
        t_s = time.monotonic() - self._t0
        with self._lock:
            self._rows.append((t_s, target_force_n, force_n, width_mm))
            while self._rows and self._rows[0][0] < t_s - self.config.plot_window_s:
                self._rows.popleft()

    def refresh(self) -> None:
        """Send the rows to the browsers (non-finite values drawn as 0)."""
        with self._lock:
            rows = list(self._rows)
        if rows:
            arr = np.asarray(rows, dtype=np.float64)
            arr = np.where(np.isfinite(arr), arr, 0.0)
            self._uplot.data = tuple(np.ascontiguousarray(arr[:, i]) for i in range(4))
