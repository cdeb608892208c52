"""Dependencies: the lab service and bearer-token authentication."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.db.base import utcnow
from app.db.models import TokenKind
from app.services.lab import Lab
from app.services.tokens import TokenCache, VerifiedToken, hash_token, lookup

#: the cookie the login URL sets for the browser (same secret as a bearer token)
TOKEN_COOKIE = "farm_token"

bearer_scheme = HTTPBearer(auto_error=False, description="an API token from `farm token create` or the login URL")


async def get_lab(request: Request) -> Lab:
    """The lab service (async: a plain attribute read needs no thread-pool hop)."""
    return _lab(request)


def _lab(request: Request) -> Lab:
    lab: Lab = request.app.state.lab
    return lab


def _unauthorized(message: str) -> HTTPException:
    return HTTPException(status_code=401, detail=message, headers={"WWW-Authenticate": "Bearer"})


def _secret(request: Request, creds: HTTPAuthorizationCredentials | None) -> str:
    if creds is not None and creds.credentials:
        return creds.credentials
    cookie = request.cookies.get(TOKEN_COOKIE)
    if cookie:
        return cookie
    raise _unauthorized(
        "missing bearer token: send 'Authorization: Bearer <token>' (create one with `farm token create`, "
        "or open the login URL `farm serve` prints)"
    )


def verify_secret(lab: Lab, cache: TokenCache, secret: str, kind: str) -> VerifiedToken:
    """The token for ``secret`` if it is live and of ``kind``; else 401."""
    digest = hash_token(secret)
    if kind == TokenKind.api:
        hit = cache.get(digest)
        if hit is not None:
            return hit
    with lab.db.session() as s:
        row = lookup(s, secret)
        if row is None:
            raise _unauthorized("invalid, expired or revoked token: create a new one with `farm token create`")
        if row.kind != kind:
            if row.kind == TokenKind.login:
                raise _unauthorized("this is a one-time login token: exchange it at POST /api/v1/auth/login")
            raise _unauthorized(f"a {row.kind} token cannot be used here")
        if kind == TokenKind.api and (row.last_used_at is None or (utcnow() - row.last_used_at).total_seconds() > 60):
            row.last_used_at = utcnow()
        token = VerifiedToken(id=row.id, name=row.name, kind=row.kind)
    if kind == TokenKind.api:
        cache.put(digest, token)
    return token


async def require_token(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]
) -> VerifiedToken:
    """Authorise the request with an api token (header or cookie); 401 otherwise.

    A token verified within the cache's lifetime is answered on the event loop; only a cache miss goes to
    the database, on the thread pool (a sync dependency would cost a thread-pool hop on every request,
    which is what queues under load).
    """
    secret = _secret(request, creds)
    cache: TokenCache = request.app.state.token_cache
    token = cache.get(hash_token(secret))
    if token is None:
        token = await run_in_threadpool(verify_secret, _lab(request), cache, secret, TokenKind.api)
    request.state.actor = token.name
    return token


async def require_token_now(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]
) -> VerifiedToken:
    """As :func:`require_token`, but entirely on the event loop, a cache miss included (one indexed
    lookup): for the emergency stop, which must not queue behind other requests for a pool thread."""
    secret = _secret(request, creds)
    token = verify_secret(_lab(request), request.app.state.token_cache, secret, TokenKind.api)
    request.state.actor = token.name
    return token


def require_login_token(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]
) -> VerifiedToken:
    """Authorise with a one-time login token; 401 otherwise."""
    secret = _secret(request, creds)
    return verify_secret(_lab(request), request.app.state.token_cache, secret, TokenKind.login)


LabDep = Annotated[Lab, Depends(get_lab)]
TokenDep = Annotated[VerifiedToken, Depends(require_token)]
UrgentTokenDep = Annotated[VerifiedToken, Depends(require_token_now)]

#: database ids in paths and queries (positive, fits every backend's INTEGER)
IdPath = Annotated[int, Path(ge=1, le=2**31 - 1)]
IdQuery = Annotated[int | None, Query(ge=1, le=2**31 - 1)]
