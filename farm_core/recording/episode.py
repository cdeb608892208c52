"""Raw episode folders: ``episode.json`` metadata, its atomic rewrite, the recording lock and the scan.

An episode folder ``DIR/<episode_id>/`` holds

- ``episode.mcap``: every stream on its own channel (see :mod:`farm_core.recording.channels`);
- ``episode.json``: metadata, written when recording starts with ``status = "recording"`` and rewritten
  atomically (temporary file + ``os.replace``) when the episode is saved (``"complete"``), fails
  (``"failed"``), or is found interrupted by :func:`scan_episodes` (``"incomplete"``);
- ``.recording.lock``: held with ``flock`` by the recording process while the episode is open; a process
  killed with ``kill -9`` releases it, which is how a scan tells an interrupted episode from a live one.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import socket
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from farm_core.atomic_files import write_json_atomic
from farm_core.errors import DataError

EPISODE_JSON = "episode.json"
EPISODE_MCAP = "episode.mcap"
LOCK_NAME = ".recording.lock"
FORMAT = "farm-episode/1"

Status = Literal["recording", "complete", "incomplete", "failed"]


@dataclass
class StreamStats:
    """Statistics of one recorded stream.

    ``dropped_frames`` is the larger of ``seq_gaps`` (samples missing by the device sequence number) and
    ``missed_periods`` (gaps longer than ``missed_period_factor`` nominal periods, counted in periods), plus
    ``overflow`` (samples the recorder itself had to drop because its encoder queue was full).
    """

    topic: str
    count: int = 0
    rate_hz: float = 0.0
    nominal_rate_hz: float | None = None
    dropped_frames: int = 0
    seq_gaps: int = 0
    missed_periods: int = 0
    overflow: int = 0
    largest_gap_ms: float = 0.0
    first_t_ns: int | None = None
    last_t_ns: int | None = None

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StreamStats:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)


@dataclass
class EpisodeMeta:
    """The content of ``episode.json``.

    Times: ``start_wall_ns`` (Unix epoch ns) and ``start_t_ns`` (the rig clock, monotonic ns) are taken at
    the same instant and anchor every ``t_ns`` of the episode to wall-clock time; MCAP ``log_time`` of a
    sample is ``start_wall_ns + (t_ns - start_t_ns)``.
    """

    episode_id: str
    task: str
    operator: str
    rig: str
    status: Status = "recording"
    format: str = FORMAT
    start_wall_ns: int = 0
    start_t_ns: int = 0
    duration_s: float = 0.0
    streams: dict[str, StreamStats] = field(default_factory=dict)
    error: str | None = None
    notes: dict[str, Any] = field(default_factory=dict)
    #: per derived stream (``force``, ``width``), what computed it (:attr:`DerivedStream.provenance`)
    derived: dict[str, dict[str, Any]] = field(default_factory=dict)
    host: str = field(default_factory=socket.gethostname)
    pid: int = field(default_factory=os.getpid)
    mcap: str = EPISODE_MCAP

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EpisodeMeta:
        streams = {k: StreamStats.from_dict(v) for k, v in d.get("streams", {}).items()}
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__ and k != "streams"}
        return cls(streams=streams, **known)


def write_meta(folder: Path, meta: EpisodeMeta) -> None:
    write_json_atomic(folder / EPISODE_JSON, meta.to_dict())


def read_meta(folder: Path) -> EpisodeMeta:
    """Read ``folder/episode.json``; raises :class:`DataError` when missing or unreadable."""
    path = folder / EPISODE_JSON
    try:
        return EpisodeMeta.from_dict(json.loads(path.read_text()))
    except FileNotFoundError as err:
        raise DataError(f"{folder} has no {EPISODE_JSON}: it is not a recorded episode") from err
    except (json.JSONDecodeError, TypeError, KeyError) as err:
        raise DataError(f"{path} is not valid episode metadata ({err}): restore it or delete the episode") from err


class EpisodeLock:
    """An exclusive ``flock`` on ``folder/.recording.lock`` held while an episode is recorded."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> bool:
        """Take the lock without waiting; False when another live process holds it."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        self._fd = fd
        return True

    def release(self, remove: bool = True) -> None:
        if self._fd is None:
            return
        if remove:
            with contextlib.suppress(OSError):
                self.path.unlink()
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None


_EP_RE = re.compile(r"^episode_(\d{4,})$")


def next_episode_id(root: Path) -> str:
    """``episode_NNNN`` one higher than any existing in ``root``."""
    highest = -1
    if root.is_dir():
        for p in root.iterdir():
            m = _EP_RE.match(p.name)
            if m:
                highest = max(highest, int(m.group(1)))
    return f"episode_{highest + 1:04d}"


def iter_episode_dirs(root: Path) -> Iterator[Path]:
    """Episode folders directly under ``root`` (those with an ``episode.json``), sorted by name."""
    if not root.is_dir():
        return
    for p in sorted(root.iterdir()):
        if p.is_dir() and (p / EPISODE_JSON).is_file():
            yield p


def scan_episodes(root: str | Path, repair: bool = True) -> list[EpisodeMeta]:
    """Metadata of every episode under ``root``; interrupted ones are marked ``incomplete``.

    An episode whose json still says ``recording`` while no live process holds its lock was interrupted
    (crash, ``kill -9``, power loss). With ``repair`` its statistics are recomputed from the readable part
    of its MCAP file and its ``episode.json`` is rewritten with ``status = "incomplete"``; the MCAP file is
    never modified.
    """
    from farm_core.recording.reader import stream_stats_from_file  # local: reader imports this module

    out: list[EpisodeMeta] = []
    for folder in iter_episode_dirs(Path(root)):
        meta = read_meta(folder)
        if meta.status == "recording":
            lock = EpisodeLock(folder)
            if lock.acquire():
                try:
                    meta.status = "incomplete"
                    meta.error = meta.error or "recording was interrupted; data is readable up to the last flush"
                    mcap_path = folder / meta.mcap
                    if mcap_path.is_file():
                        stats, duration_s = stream_stats_from_file(mcap_path, meta)
                        meta.streams = stats
                        meta.duration_s = duration_s
                    if repair:
                        write_meta(folder, meta)
                finally:
                    lock.release(remove=repair)
        out.append(meta)
    return out
