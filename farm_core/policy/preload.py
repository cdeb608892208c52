"""Loading the policy stack before the simulator renders.

Loading triton's LLVM (through torch and diffusers) into a process whose MuJoCo renderer already loaded
Mesa's (EGL, llvmpipe) crashes the process; importing it before the first render is safe. A process that
renders and then trains or runs a policy calls :func:`preload_policy_stack` first.
"""

from __future__ import annotations


def preload_policy_stack() -> None:
    """Import the training stack (torch, diffusers and, through them, triton) now (idempotent)."""
    # the import itself is the point: at call time, not when this module is imported
    import farm_core.policy.train  # noqa: F401
