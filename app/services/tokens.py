"""Bearer tokens: random secrets shown once, stored only as SHA-256 hashes, compared in constant time.

Two kinds: ``api`` tokens (``farm token create``) authorise every endpoint; a ``login`` token is the
one-time secret ``farm serve`` prints in its login URL, exchanged once for an api token.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.base import utcnow
from app.db.models import ApiToken, TokenKind

TOKEN_PREFIX = "farm_"


def hash_token(token: str) -> str:
    """Hex SHA-256 of the token (a 256-bit random secret needs no slow hash)."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def new_secret() -> str:
    """A fresh token string: ``farm_`` plus 43 URL-safe characters (256 bits)."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


@dataclass(frozen=True)
class VerifiedToken:
    id: int
    name: str
    kind: str


def create_token(s: Session, name: str, kind: str = TokenKind.api, expires_at: datetime | None = None) -> str:
    """Store a new token and return its secret (the only time it is visible)."""
    secret = new_secret()
    s.add(ApiToken(name=name, kind=kind, token_hash=hash_token(secret), prefix=secret[:12], expires_at=expires_at))
    s.flush()
    return secret


def lookup(s: Session, secret: str) -> ApiToken | None:
    """The live (not revoked, not expired, not used-up) token row for ``secret``, else None."""
    digest = hash_token(secret)
    row = s.scalar(select(ApiToken).where(ApiToken.token_hash == digest))
    if row is None or not hmac.compare_digest(row.token_hash, digest):
        return None
    now = utcnow()
    if row.revoked_at is not None or (row.expires_at is not None and row.expires_at <= now):
        return None
    if row.kind == TokenKind.login and row.used_at is not None:
        return None
    return row


class TokenCache:
    """Remembers verified api tokens for ``ttl_s`` so that busy clients do not hit the database per request."""

    def __init__(self, ttl_s: float) -> None:
        self.ttl_s = ttl_s
        self._entries: dict[str, tuple[float, VerifiedToken]] = {}
        self._lock = threading.Lock()

    def get(self, digest: str) -> VerifiedToken | None:
        if self.ttl_s <= 0:
            return None
        with self._lock:
            hit = self._entries.get(digest)
            if hit is None or hit[0] < time.monotonic():
                self._entries.pop(digest, None)
                return None
            return hit[1]

    def put(self, digest: str, token: VerifiedToken) -> None:
        if self.ttl_s <= 0:
            return
        with self._lock:
            if len(self._entries) > 10_000:
                self._entries.clear()
            self._entries[digest] = (time.monotonic() + self.ttl_s, token)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
