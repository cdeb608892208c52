"""Where FARM Lab keeps files it can always make again (generated textures, converted networks)."""

from __future__ import annotations

import os
from pathlib import Path

#: environment variable that moves the cache (default ``~/.cache/farm-lab``)
CACHE_ENV = "FARM_CACHE_DIR"


def cache_dir(kind: str) -> Path:
    """``$FARM_CACHE_DIR/<kind>`` or ``~/.cache/farm-lab/<kind>``, created if missing. Everything in it can
    be deleted at any time; it is rebuilt on use."""
    root = os.environ.get(CACHE_ENV)
    base = Path(root) if root else Path.home() / ".cache" / "farm-lab"
    path = base / kind
    path.mkdir(parents=True, exist_ok=True)
    return path
