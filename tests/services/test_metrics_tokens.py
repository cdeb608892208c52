"""Evaluation figures (hand-computed) and token hashing."""

from __future__ import annotations

import hashlib

import pytest

from app.services.metrics import equal_mass_w1, wilson_interval
from app.services.tokens import TOKEN_PREFIX, TokenCache, VerifiedToken, hash_token, new_secret


def test_wilson_interval_matches_the_textbook_values() -> None:
    lo, hi = wilson_interval(19, 20)
    assert lo == pytest.approx(0.7639, abs=1e-4) and hi == pytest.approx(0.9911, abs=1e-4)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_w1_weights_each_trajectory_equally() -> None:
    # demos: one long trace at 0 N, one short trace at -2 N -> equal-mass: half the mass at each value
    demos = [[0.0, 0.0, 0.0], [-2.0]]
    assert equal_mass_w1(demos, [[0.0]]) == pytest.approx(1.0)  # pooled uniform weights would give 0.5
    assert equal_mass_w1(demos, [[-1.0]]) == pytest.approx(1.0)
    assert equal_mass_w1(demos, demos) == pytest.approx(0.0)
    assert equal_mass_w1([], [[1.0]]) is None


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
