"""Errors raised by the services; ``app/api/errors.py`` maps them (and farm_core's) to HTTP status codes."""

from __future__ import annotations


class ServiceError(Exception):
    """Base of the service errors; the message is shown to the client as ``detail``."""


class ConflictError(ServiceError):
    """The request conflicts with the current state (the rig is busy, the job already finished, ...)."""


class NotFoundError(ServiceError):
    """The named resource does not exist."""


class InvalidRequestError(ServiceError):
    """The request is well-formed but cannot be carried out as asked (bad reference, wrong state of input)."""


class UnavailableError(ServiceError):
    """A part the request needs is not available (rig not connected, component not installed)."""
