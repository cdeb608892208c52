"""Drive :class:`FrankyArm` against a running franky-sim and print what happened as one JSON line.

Run as ``python -m tests.devices.franky_sim_check HOST`` (tracking) or ``... reaction HOST TABLE_Z`` (the
force reaction against :mod:`farm_core.devices.emulators.franka_table`) by ``test_franka.py``: libfranka keeps native
threads alive after a robot is released, so the check runs in its own process and leaves the test
process clean.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from farm_core.devices.franka import FrankyArm
from farm_core.errors import SafetyError


def main(host: str) -> dict[str, object]:
    out: dict[str, object] = {}
    settings = {"ip": host, "realtime": "ignore", "relative_dynamics_factor": 0.2, "state_rate_hz": 50.0}
    with FrankyArm.from_settings("sim.arm", settings) as arm:
        state = arm.read(timeout_s=2.0)
        T0 = arm.current_pose()
        out["state_matches_pose"] = bool(np.allclose(state.T_base_ee, T0, atol=2e-3))
        out["state_error"] = state.error
        out["wrench_shape"] = list(state.wrench_ee.shape)
        # stream a 4 cm descent at 20 Hz, the way the policy runner streams targets
        for k in range(1, 21):
            T = T0.copy()
            T[2, 3] -= 0.04 * k / 20
            arm.send_target(T)
            time.sleep(0.05)
        time.sleep(0.7)
        reached = arm.current_pose()
        out["descent_m"] = float(T0[2, 3] - reached[2, 3])
        out["rotation_kept"] = bool(np.allclose(reached[:3, :3], T0[:3, :3], atol=0.05))
        far = reached.copy()
        far[0, 3] += 0.5
        try:
            arm.send_target(far)
            out["far_target"] = "accepted"
        except SafetyError as err:
            out["far_target"] = str(err)
        arm.stop()
        held = arm.current_pose()
        time.sleep(0.3)
        out["drift_after_stop_m"] = float(np.linalg.norm(arm.current_pose()[:3, 3] - held[:3, 3]))
        out["error_after_stop"] = arm.error
        arm.recover()
        out["seq_advanced"] = arm.read(timeout_s=1.0).seq > state.seq
    out["connected_after"] = arm.connected
    return out


def reaction(host: str, table_z_m: float) -> dict[str, object]:
    """Press down into the emulator's virtual table until the force reaction stops the arm, then recover."""
    out: dict[str, object] = {}
    settings = {"ip": host, "realtime": "ignore", "force_limit_n": 15.0, "state_rate_hz": 100.0}
    with FrankyArm.from_settings("sim.arm", settings) as arm:
        T0 = arm.current_pose()
        out["start_z_m"] = float(T0[2, 3])
        max_fz = 0.0
        for k in range(1, 81):
            T = T0.copy()
            T[2, 3] = T0[2, 3] - 0.001 * k  # 1 mm per step (2 cm/s) down to 8 cm below the start
            try:
                arm.send_target(T)
            except SafetyError as err:
                out["refused"] = str(err)
                break
            time.sleep(0.05)
            max_fz = max(max_fz, float(arm.read(timeout_s=1.0).wrench_ee[2]))
        out["max_force_z_n"] = max_fz
        out["error"] = arm.error
        out["state_error"] = arm.read(timeout_s=1.0).error
        out["penetration_m"] = float(table_z_m - arm.current_pose()[2, 3])
        time.sleep(1.0)  # the stop motion only damps: the table pushes the arm back out
        arm.recover()
        out["error_after_recover"] = arm.error
        T = arm.current_pose()
        T[2, 3] = table_z_m + 0.03
        arm.send_target(T)
        time.sleep(1.0)
        out["error_after_lift"] = arm.error
        out["lifted_z_m"] = float(arm.current_pose()[2, 3])
    return out


if __name__ == "__main__":
    if sys.argv[1] == "reaction":
        print(json.dumps(reaction(sys.argv[2], float(sys.argv[3]))))
    else:
        print(json.dumps(main(sys.argv[1])))
