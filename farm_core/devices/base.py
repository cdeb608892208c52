"""The behaviour every device shares: connect/disconnect, context manager, blocking and latest reads.

A driver publishes samples into a :class:`SampleBuffer`; :meth:`Device.read` blocks until a sample newer
than the caller's last one arrives, :meth:`Device.read_latest` returns the newest sample at once and fails
when it is older than ``max_age_s``.
"""

from __future__ import annotations

import dataclasses
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from types import TracebackType
from typing import Generic, Protocol, Self, TypeVar

import numpy as np

from farm_core.clock import Clock, MonotonicClock, s_to_ns
from farm_core.errors import DeviceError, NotConnectedError, StaleSampleError


class _Timestamped(Protocol):
    @property
    def t_ns(self) -> int: ...


S = TypeVar("S", bound=_Timestamped)


def freeze_arrays(sample: object) -> None:
    """Make the numpy arrays of a dataclass sample read-only, in place.

    A published sample is shared by every reader (the recorder, the live view, the controller): nobody may
    change what another records, and readers may key results on a frame's image (the force estimator does,
    so the recorder and the live view estimate each tactile frame once).
    """
    if not dataclasses.is_dataclass(sample):
        return
    for f in dataclasses.fields(sample):
        value = getattr(sample, f.name)
        if isinstance(value, np.ndarray) and value.flags.writeable:
            value.setflags(write=False)


class SampleBuffer(Generic[S]):
    """Thread-safe holder of the newest sample with a condition to wait for the next one, and subscribers
    that receive every sample in order (for consumers that must not lose any, like the recorder)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._latest: S | None = None
        self._count = 0
        self._subscribers: tuple[Callable[[S], None], ...] = ()

    def publish(self, sample: S) -> None:
        with self._cond:
            self._latest = sample
            self._count += 1
            self._cond.notify_all()
            subscribers = self._subscribers
        for fn in subscribers:
            fn(sample)

    def subscribe(self, fn: Callable[[S], None]) -> Callable[[], None]:
        """Call ``fn(sample)`` on the publishing thread for every later sample; returns an unsubscribe.

        ``fn`` must be quick (a queue put): it runs inside the driver's or simulation's publishing loop.
        """
        with self._cond:
            self._subscribers = (*self._subscribers, fn)

        def unsubscribe() -> None:
            with self._cond:
                self._subscribers = tuple(f for f in self._subscribers if f is not fn)

        return unsubscribe

    @property
    def count(self) -> int:
        """Number of samples published so far."""
        with self._cond:
            return self._count

    def latest(self) -> tuple[S | None, int]:
        """The newest sample (or None) and its sequence count."""
        with self._cond:
            return self._latest, self._count

    def wait_newer(self, seen_count: int, timeout_s: float) -> tuple[S, int] | None:
        """Wait until more than ``seen_count`` samples were published; None on timeout."""
        with self._cond:
            ok = self._cond.wait_for(lambda: self._count > seen_count, timeout=timeout_s)
            if not ok or self._latest is None:
                return None
            return self._latest, self._count


class Device(ABC, Generic[S]):
    """Base of every device interface.

    Subclasses implement :meth:`_connect` and :meth:`_disconnect` and publish samples with
    :meth:`_publish`. ``name`` identifies the device in messages and recordings.
    """

    kind: str = "device"

    def __init__(self, name: str, clock: Clock | None = None) -> None:
        self.name = name
        self.clock: Clock = clock or MonotonicClock()
        self._buffer: SampleBuffer[S] = SampleBuffer()
        self._connected = False
        self._seen = threading.local()

    # -- lifecycle -------------------------------------------------------------------------------
    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _disconnect(self) -> None: ...

    def connect(self) -> None:
        """Open the device; idempotent. Raises :class:`DeviceError` with advice when it cannot."""
        if self._connected:
            return
        self._connect()
        self._connected = True

    def disconnect(self) -> None:
        """Close the device and leave the hardware safe; idempotent."""
        if not self._connected:
            return
        try:
            self._disconnect()
        finally:
            self._connected = False

    @property
    def connected(self) -> bool:
        return self._connected

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.disconnect()

    def require_connected(self) -> None:
        """Raise :class:`NotConnectedError` unless connected."""
        if not self._connected:
            raise NotConnectedError(
                f"{self.kind} '{self.name}' is not connected: call connect() (or use it in a with-block) first"
            )

    # -- samples ---------------------------------------------------------------------------------
    def _publish(self, sample: S) -> None:
        freeze_arrays(sample)
        self._buffer.publish(sample)

    def subscribe(self, fn: Callable[[S], None]) -> Callable[[], None]:
        """Receive every sample this device publishes from now on (see :meth:`SampleBuffer.subscribe`)."""
        return self._buffer.subscribe(fn)

    @property
    def sample_count(self) -> int:
        return self._buffer.count

    def read(self, timeout_s: float = 1.0) -> S:
        """Block until a sample newer than the last one this thread read arrives, and return it."""
        self.require_connected()
        seen = getattr(self._seen, "count", 0)
        got = self._buffer.wait_newer(seen, timeout_s)
        if got is None:
            raise DeviceError(
                f"{self.kind} '{self.name}' delivered no new sample within {timeout_s:.3f} s: "
                "check that it is streaming (cable, driver, or the simulation running)"
            )
        sample, count = got
        self._seen.count = count
        return sample

    def read_latest(self, max_age_s: float) -> S:
        """Return the newest sample now; raise :class:`StaleSampleError` if none or older than max_age_s."""
        self.require_connected()
        sample, _ = self._buffer.latest()
        if sample is None:
            raise StaleSampleError(f"{self.kind} '{self.name}' has produced no sample yet")
        age_ns = self.clock.now_ns() - sample.t_ns
        if age_ns > s_to_ns(max_age_s):
            raise StaleSampleError(
                f"{self.kind} '{self.name}': latest sample is {age_ns / 1e6:.1f} ms old "
                f"(allowed {max_age_s * 1e3:.1f} ms)"
            )
        return sample

    def latest_sample(self) -> S | None:
        """The newest sample however old, without waiting (None before the first); for status displays."""
        sample, _ = self._buffer.latest()
        return sample
