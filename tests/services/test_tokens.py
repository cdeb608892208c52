"""Token hashing and the verified-token cache."""

from __future__ import annotations

import hashlib

from app.services.tokens import TOKEN_PREFIX, TokenCache, VerifiedToken, hash_token, new_secret


def test_tokens_are_random_and_hashed_with_sha256() -> None:
    a, b = new_secret(), new_secret()
    assert a != b and a.startswith(TOKEN_PREFIX) and len(a) > 40
    assert hash_token(a) == hashlib.sha256(a.encode()).hexdigest()


def test_token_cache_expires() -> None:
    cache = TokenCache(ttl_s=0.05)
    tok = VerifiedToken(1, "x", "api")
    cache.put("d", tok)
    assert cache.get("d") == tok
    import time

    time.sleep(0.08)
    assert cache.get("d") is None
    assert TokenCache(ttl_s=0).get("d") is None
