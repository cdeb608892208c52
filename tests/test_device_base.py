"""The device base: every sample reaches subscribers in order; read() may skip, subscribers never do."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from farm_core.devices.base import Device
from farm_core.errors import NotConnectedError, StaleSampleError


@dataclass(frozen=True)
class _Sample:
    t_ns: int


class _Counter(Device[_Sample]):
    """A device whose samples the test publishes by hand."""

    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass

    def emit(self, t_ns: int) -> None:
        self._publish(_Sample(t_ns))


def test_subscribers_get_every_sample_in_order() -> None:
    dev = _Counter("counter")
    got: list[int] = []
    with dev:
        unsubscribe = dev.subscribe(lambda s: got.append(s.t_ns))
        for t in range(1, 6):
            dev.emit(t)
        assert dev.read(timeout_s=0.1).t_ns == 5  # read() returns the newest only
        unsubscribe()
        dev.emit(6)
    assert got == [1, 2, 3, 4, 5]


def test_use_before_connect_and_stale_latest() -> None:
    dev = _Counter("counter")
    with pytest.raises(NotConnectedError, match="connect"):
        dev.read_latest(1.0)
    with dev:
        with pytest.raises(StaleSampleError, match="no sample"):
            dev.read_latest(1.0)
        dev.emit(0)  # t_ns = 0 on the monotonic clock: very old
        with pytest.raises(StaleSampleError, match="old"):
            dev.read_latest(0.001)


@dataclass(frozen=True)
class _Frame:
    t_ns: int
    image: np.ndarray


class _Camera(Device[_Frame]):
    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass

    def emit(self, image: np.ndarray) -> None:
        self._publish(_Frame(1, image))


def test_published_arrays_are_read_only() -> None:
    """Readers share a published sample: none of them can change what another records."""
    dev = _Camera("camera")
    with dev:
        dev.emit(np.zeros((4, 4), np.uint8))
        frame = dev.read(timeout_s=0.1)
        with pytest.raises(ValueError, match="read-only"):
            frame.image[0, 0] = 1
    assert not frame.image.any()
