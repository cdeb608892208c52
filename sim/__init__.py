"""MuJoCo simulation of the FARM rig: models, the simulated devices, the three tasks, scripted experts."""

from __future__ import annotations

import importlib.util
import os


def _load_triton_before_egl() -> None:
    """Load triton's LLVM before Mesa's.

    MuJoCo renders headless through EGL (Mesa llvmpipe, which loads its own LLVM). Importing triton (which
    torch and diffusers pull in) after an EGL context exists crashes the process with a segmentation fault
    in triton's native module; loaded first, both live side by side. Only done where EGL rendering is used.
    """
    if os.environ.get("MUJOCO_GL", "egl") != "egl":
        return
    if importlib.util.find_spec("triton") is not None:
        importlib.import_module("triton")


_load_triton_before_egl()
