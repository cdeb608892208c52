"""FARM core: the robotics library (devices, force, control, recording, datasets, policy, eval).

Never imports fastapi, sqlalchemy, ``app`` or ``sim``; simulated drivers are found by import path.
"""

__version__ = "0.1.0"
