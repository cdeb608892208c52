"""The ONE place that maps errors to HTTP status codes; every error answers ``{"detail": message}``.

| error | status |
| --- | --- |
| ``NotFoundError`` | 404 |
| ``ConflictError``, ``farm_core.errors.SafetyError`` | 409 |
| ``farm_core.errors.ConfigurationError``, ``InvalidRequestError``, request validation | 422 |
| ``farm_core.errors.DataError`` | 400 |
| ``farm_core.errors.DeviceError`` (incl. ``NotConnectedError``), ``CalibrationError``, ``UnavailableError`` | 503 |
| any other ``FarmError`` | 400 |
| anything unexpected | 500 (logged) |
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.services.errors import ConflictError, InvalidRequestError, NotFoundError, ServiceError, UnavailableError
from farm_core.errors import (
    CalibrationError,
    ConfigurationError,
    DataError,
    DeviceError,
    FarmError,
    SafetyError,
)

log = logging.getLogger(__name__)

#: most specific first
STATUS_BY_ERROR: tuple[tuple[type[BaseException], int], ...] = (
    (NotFoundError, 404),
    (ConflictError, 409),
    (InvalidRequestError, 422),
    (UnavailableError, 503),
    (SafetyError, 409),
    (ConfigurationError, 422),
    (DataError, 400),
    (DeviceError, 503),
    (CalibrationError, 503),
    (FarmError, 400),
    (ServiceError, 400),
)


def status_for(err: BaseException) -> int:
    """The HTTP status code for an exception (500 when it is not one of ours)."""
    for cls, code in STATUS_BY_ERROR:
        if isinstance(err, cls):
            return code
    return 500


def error_body(message: str, **extra: Any) -> dict[str, Any]:
    return {"detail": message, **extra}


#: documented on every route: the shape of an error answer
ERROR_SCHEMA = {
    "content": {
        "application/json": {
            "schema": {
                "type": "object",
                "properties": {"detail": {"type": "string"}},
                "required": ["detail"],
            }
        }
    }
}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for the given error codes."""
    text = {
        400: "bad data",
        401: "missing or invalid bearer token",
        404: "not found",
        409: "conflicts with the current state",
        422: "invalid request",
        503: "the rig or a component is not available",
    }
    return {c: {"description": text.get(c, "error"), **ERROR_SCHEMA} for c in codes}


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers on ``app``."""

    async def on_known(request: Request, exc: Exception) -> JSONResponse:
        code = status_for(exc)
        if code >= 500 and code != 503:
            log.exception("unexpected error on %s %s", request.method, request.url.path, exc_info=exc)
        return JSONResponse(error_body(str(exc) or type(exc).__name__), status_code=code)

    async def on_http(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return JSONResponse(error_body(detail), status_code=exc.status_code, headers=exc.headers)

    async def on_validation(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        parts = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e.get("loc", ()))
            parts.append(f"{loc}: {e.get('msg', 'invalid')}")
        return JSONResponse(
            error_body("; ".join(parts) or "invalid request", errors=_jsonable(exc.errors())), status_code=422
        )

    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path, exc_info=exc)
        return JSONResponse(error_body(f"internal error: {type(exc).__name__}: {exc}"), status_code=500)

    for cls in (ServiceError, FarmError):
        app.add_exception_handler(cls, on_known)
    app.add_exception_handler(StarletteHTTPException, on_http)
    app.add_exception_handler(RequestValidationError, on_validation)
    app.add_exception_handler(Exception, on_unexpected)


def _jsonable(errors: Any) -> Any:
    from fastapi.encoders import jsonable_encoder

    try:
        return jsonable_encoder(errors)
    except Exception:
        return []
