"""franky-sim (the libfranka protocol on loopback) with a virtual table, for force-reaction tests.

franky-sim 1.0.4 reports no external wrench (``O_F_ext_hat_K`` is always zero), so a force reaction can
never fire against it. This launcher runs franky-sim's MuJoCo server with one addition: a horizontal
table at ``table_z_m`` (robot base frame). When the flange TCP goes below it, a spring-damper pushes back
(``stiffness_n_per_m``, ``damping_n_s_per_m``); the force is applied to the hand body in MuJoCo and
reported in ``O_F_ext_hat_K``/``K_F_ext_hat_K`` of the state stream, as a real FR3's estimate would be.

Run: ``python -m farm_core.devices.emulators.franka_table --hostname 127.0.0.61 --table-z 0.45``; it prints
``Connect to the server using '<host>'`` when ready. Without ``--table-z`` it is franky-sim as it comes.
``--exit-on-stdin-eof`` ends the server when its standard input closes, so a server started by another
process (the emulated rig) never outlives it. Needs ``franky-sim`` (``pip install franky-sim==1.0.4``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import threading
from typing import Any

import numpy as np

#: distance from the hand body to the TCP between the fingertips along the hand's z axis (FR3 + hand)
HAND_TO_TCP_M = 0.1034


def make_table_robot_class(base: type) -> type:
    """A subclass of franky-sim's ``FrankaMujocoRobot`` with the virtual table."""

    class TableRobot(base):
        table_z_m = 0.0
        stiffness_n_per_m = 3000.0
        damping_n_s_per_m = 60.0
        prefix = "robot0_"

        def _pre_step(self) -> None:
            super()._pre_step()
            import mujoco

            data, model = self._data, self._model
            if data is None or model is None:
                return
            hand = getattr(self, "_hand_id", None)
            if hand is None:
                hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.prefix + "hand")
                self._hand_id = hand
            R = data.xmat[hand].reshape(3, 3)
            tcp = data.xpos[hand] + R[:, 2] * HAND_TO_TCP_M
            vel = np.zeros(6)
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, hand, vel, 0)
            depth = self.table_z_m - float(tcp[2])
            fz = 0.0
            if depth > 0:
                fz = max(0.0, self.stiffness_n_per_m * depth - self.damping_n_s_per_m * float(vel[5]))
            force = np.array([0.0, 0.0, fz])
            torque = np.cross(tcp - data.xipos[hand], force)
            data.xfrc_applied[hand, :3] = force
            data.xfrc_applied[hand, 3:] = torque
            self._ext_wrench = np.concatenate([force, torque])

        @property
        def state(self) -> Any:
            s = super().state
            w = getattr(self, "_ext_wrench", np.zeros(6))
            wrench = tuple(float(v) for v in w)
            return s.replace(O_F_ext_hat_K=wrench, K_F_ext_hat_K=wrench)

    return TableRobot


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="franky-sim with a virtual table (force reactions)")
    parser.add_argument("--hostname", required=True, help="loopback address to serve on, e.g. 127.0.0.61")
    parser.add_argument(
        "--table-z", type=float, default=None, help="table height in the robot base (m); none: no table"
    )
    parser.add_argument("--stiffness", type=float, default=3000.0, help="table stiffness (N/m)")
    parser.add_argument("--exit-on-stdin-eof", action="store_true", help="stop when standard input closes")
    args = parser.parse_args(argv)
    if not args.hostname.startswith("127."):
        parser.error("serve on a loopback address (127.0.0.0/8) only")
    import franky_sim
    from franky_sim.mujoco_simulator import FrankaMujocoRobot, MujocoSimulator

    if args.exit_on_stdin_eof:
        threading.Thread(target=_exit_on_stdin_eof, name="stdin-eof", daemon=True).start()
    with MujocoSimulator(enable_visualization=False) as sim:
        robot = sim.add_robot()
        if args.table_z is not None:
            robot.__class__ = make_table_robot_class(FrankaMujocoRobot)
            robot.table_z_m = args.table_z
            robot.stiffness_n_per_m = args.stiffness
        with franky_sim.SimulationServer(sim, hostname_candidates=[args.hostname]) as server:
            print(f"Connect to the server using '{robot.hostname}' as the robot IP address", flush=True)
            with contextlib.suppress(KeyboardInterrupt):
                server.run_forever()


def _exit_on_stdin_eof() -> None:
    """Block until standard input closes, then end the process at once (the server thread does not return)."""
    for _ in sys.stdin:
        pass
    os._exit(0)


if __name__ == "__main__":
    main(sys.argv[1:])
