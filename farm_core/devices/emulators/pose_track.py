"""A recorded tracker pose track (``pose.npz`` of :mod:`farm_core.devices.emulators.episode_playback`),
played in a loop by the NatNet emulator. numpy only: the emulator process that plays it starts quickly."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from farm_core.errors import DataError

#: (position m, quaternion x, y, z, w, tracked) of one instant
Pose = tuple[tuple[float, float, float], tuple[float, float, float, float], bool]


class PoseTrack:
    """A recorded pose track played in a loop: ``pose_at(t_s)`` is the sample recorded last at or before
    ``t_s`` modulo the track's length (sample and hold, as a tracker repeats its last frame)."""

    def __init__(self, path: str | Path) -> None:
        with np.load(path) as z:
            self.t_s = np.asarray(z["t_s"], dtype=np.float64)
            self.position_m = np.asarray(z["position_m"], dtype=np.float64)
            self.quaternion_xyzw = np.asarray(z["quaternion_xyzw"], dtype=np.float64)
            self.tracked = np.asarray(z["tracked"], dtype=bool)
        if len(self.t_s) < 2:
            raise DataError(f"pose track {path} has fewer than two samples")
        # one period longer than the last sample, so the loop does not drop the last pose
        self.period_s = float(self.t_s[-1] + (self.t_s[-1] - self.t_s[0]) / (len(self.t_s) - 1))

    def pose_at(self, t_s: float) -> Pose:
        """(position m, quaternion x, y, z, w, tracked) at ``t_s`` seconds since the playback started."""
        i = int(np.searchsorted(self.t_s, t_s % self.period_s, side="right")) - 1
        i = min(max(i, 0), len(self.t_s) - 1)
        p, q = self.position_m[i], self.quaternion_xyzw[i]
        position = (float(p[0]), float(p[1]), float(p[2]))
        return position, (float(q[0]), float(q[1]), float(q[2]), float(q[3])), bool(self.tracked[i])
