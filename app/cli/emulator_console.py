"""``farm serve --rig emulated``: fault commands typed on the server's standard input reach the emulators.

Each line read from standard input (``unplug gripper``, ``stall pose``, ``resume pose``, ``stall tactile``,
``resume tactile``, ``register torque_enable``) goes to the emulated rig's bus host
(:meth:`farm_core.rig.emulated.EmulatedHardware.command`); its answer is printed on standard output as one
JSON line ``{"emulator": LINE, ...answer}``. A person rehearses a fault with it; the tests inject faults
mid-rollout through it, as they would pull a cable. The console ends with standard input.
"""

from __future__ import annotations

import json
import sys
import threading
from typing import TextIO

from farm_core.errors import FarmError
from farm_core.rig.emulated import EmulatedHardware


def _serve(hardware: EmulatedHardware, commands: TextIO, answers: TextIO) -> None:
    for raw in commands:
        line = raw.strip()
        if not line:
            continue
        try:
            answer = hardware.command(line)
        except FarmError as err:
            answer = {"ok": False, "error": str(err)}
        answers.write(json.dumps({"emulator": line, **answer}) + "\n")
        answers.flush()


def start_emulator_console(
    hardware: EmulatedHardware, commands: TextIO | None = None, answers: TextIO | None = None
) -> threading.Thread:
    """Forward the lines of ``commands`` (standard input) to ``hardware`` on a daemon thread; answers go to
    ``answers`` (standard output). Returns the thread."""
    th = threading.Thread(
        target=_serve,
        args=(hardware, commands or sys.stdin, answers or sys.stdout),
        name="farm-emulator-console",
        daemon=True,
    )
    th.start()
    return th
