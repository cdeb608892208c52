"""One exception tree for the whole library.

Every vendor exception is wrapped in one of these with a message that says what to do next; the API maps
them to HTTP status codes in one place (``app/api/errors.py``).
"""

from __future__ import annotations


class FarmError(Exception):
    """Base of every error raised on purpose by farm_core."""


class ConfigurationError(FarmError, ValueError):
    """A configuration file, field or argument is invalid; the message names the field."""


class DeviceError(FarmError):
    """A device is missing, not connected, or misbehaves."""


class NotConnectedError(DeviceError):
    """A device was used before ``connect()`` or after ``disconnect()``."""


class StaleSampleError(DeviceError):
    """The latest sample is older than the caller allows (or there is none yet)."""


class CommunicationError(DeviceError):
    """A transport (serial, USB, network) failed: timeout, CRC error, unplugged cable."""


class CalibrationError(FarmError):
    """A calibration is missing, ill-conditioned or does not fit its data."""


class SafetyError(FarmError):
    """A safety limit was hit (workspace, speed, force/torque) or the emergency stop is active."""


class DataError(FarmError, ValueError):
    """Recorded data, a dataset or a checkpoint is missing, corrupted or inconsistent."""
