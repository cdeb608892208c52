"""Moving an earlier run's outputs aside before a new run writes over them.

A run that starts over in a folder (``farm train --no-resume``, ``farm force train`` into a folder that
holds weights) first renames what the earlier run left there to ``previous-runs/<UTC time>/`` inside that
folder: a rename on one file system, so nothing is copied, and nothing is lost half-way.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterable
from pathlib import Path

log = logging.getLogger(__name__)

#: the folder of an output folder that earlier runs' files go to when a new run starts there
PREVIOUS_RUNS_DIR = "previous-runs"


def archive_outputs(out_dir: Path, names: Iterable[str]) -> Path | None:
    """Move the entries ``names`` of ``out_dir`` that exist (files or folders) to a new
    ``out_dir/previous-runs/<UTC time>/``; returns that folder, or None when none existed."""
    found = [out_dir / n for n in names if (out_dir / n).exists()]
    if not found:
        return None
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    dest = out_dir / PREVIOUS_RUNS_DIR / stamp
    n = 1
    while dest.exists():  # two runs within a second
        n += 1
        dest = out_dir / PREVIOUS_RUNS_DIR / f"{stamp}-{n}"
    dest.mkdir(parents=True)
    for p in found:
        os.replace(p, dest / p.name)
    log.info("the earlier run's files in %s are now in %s", out_dir, dest)
    return dest
