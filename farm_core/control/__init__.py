"""Deployment control: the dual-mode gripper controller, PID, safety limits, and the policy runner.

Import submodules directly (``farm_core.control.dual_mode``, ``.runner`` with ``.actions``, ``.observation``,
``.schedule`` and ``.runner_config``, ``.safety``, ``.rotation``,
``.plant`` for the analytic test plant, ``.scripted`` for scripted policies).
"""

from farm_core.control.dual_mode import DualModeConfig, DualModeController, GripperMode
from farm_core.control.pid import PID, PIDConfig
from farm_core.control.safety import SafetyConfig, SafetyLimits

__all__ = [
    "PID",
    "DualModeConfig",
    "DualModeController",
    "GripperMode",
    "PIDConfig",
    "SafetyConfig",
    "SafetyLimits",
]
