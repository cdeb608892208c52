"""The foxglove SDK's per-message warnings after a failed MCAP write: one line per kind, the repeats counted."""

from __future__ import annotations

import contextlib
import logging
import os

import foxglove
import pytest
from foxglove import Channel, Context
from foxglove.mcap import MCAPWriteOptions

from farm_core.recording.sink_warnings import SINK_LOGGER, RepeatLimiter, limit_sink_warnings

#: the SDK's warning for each message logged after its sink's first failed write
AFTER_FAILURE = "error logging message: McapError(AttemptedWriteAfterFailure)"


def _record(message: str) -> logging.LogRecord:
    return logging.LogRecord(SINK_LOGGER, logging.WARNING, __file__, 1, message, None, None)


def test_a_repeated_message_is_held_back_for_the_window_and_counted_after_it() -> None:
    now = [100.0]
    limiter = RepeatLimiter(window_s=10.0, clock=lambda: now[0])
    assert limiter.filter(_record("disk full"))
    now[0] += 4.0
    assert not limiter.filter(_record("disk full"))
    assert limiter.filter(_record("another failure"))  # each text has its own window
    now[0] += 5.0
    assert not limiter.filter(_record("disk full"))
    assert limiter.held_back("disk full") == 2
    now[0] += 1.5  # 10.5 s after the one let through
    record = _record("disk full")
    assert limiter.filter(record)
    assert record.getMessage() == "disk full (2 more like it in the last 10 s not shown)"
    assert limiter.held_back("disk full") == 0
    with pytest.raises(ValueError, match="> 0 s"):
        RepeatLimiter(window_s=0.0)


def test_a_full_disk_gives_one_sdk_warning_per_kind_not_one_per_message(caplog: pytest.LogCaptureFixture) -> None:
    """/dev/full fails every write with ENOSPC, as a full disk does; the SDK warns on each later message."""
    limiter = limit_sink_warnings()
    assert limit_sink_warnings() is limiter  # installed once
    held_before = limiter.held_back(AFTER_FAILURE)
    ctx = Context()
    writer = foxglove.open_mcap(
        "/dev/full", allow_overwrite=True, context=ctx, writer_options=MCAPWriteOptions(chunk_size=16384)
    )
    try:
        chan = Channel("/x", message_encoding="json", context=ctx)
        with caplog.at_level(logging.WARNING, logger=SINK_LOGGER):
            for _ in range(300):  # several chunks' worth: chunks are written, and fail, while messages are logged
                chan.log(b'{"a": "' + os.urandom(100).hex().encode() + b'"}')
        with pytest.raises(Exception, match="MCAP error"):
            writer.flush()
    finally:
        with contextlib.suppress(Exception):
            writer.close()
    texts = [r.getMessage() for r in caplog.records if r.name == SINK_LOGGER]
    assert len(texts) == len(set(texts)) <= 2, texts[:5]
    # the messages after the first chunk's failed write were all warned about, and all but one held back
    assert limiter.held_back(AFTER_FAILURE) - held_before >= 200
