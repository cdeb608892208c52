"""Authentication over real HTTP: every endpoint but health answers 401 without a valid token."""

from __future__ import annotations

import re

import httpx

from app.db.models import TokenKind
from app.services.tokens import create_token
from tests.api.conftest import LiveServer

PUBLIC = {("GET", "/api/v1/health")}


def _concrete(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "1", path)


def _operations(srv: LiveServer) -> list[tuple[str, str]]:
    schema = httpx.get(f"{srv.url}/api/v1/openapi.json", timeout=10).json()
    ops = []
    for path, item in schema["paths"].items():
        for method in item:
            if method in ("get", "post", "put", "patch", "delete"):
                ops.append((method.upper(), path))
    return ops


def test_every_endpoint_but_health_needs_a_token(live_server: LiveServer) -> None:
    ops = _operations(live_server)
    assert len(ops) >= 30, ops
    with live_server.client(token=None) as anon, live_server.client(token="farm_not-a-real-token") as bad:
        for method, path in ops:
            url = _concrete(path)
            if (method, path) in PUBLIC:
                assert anon.request(method, url).status_code == 200
                continue
            for client in (anon, bad):
                r = client.request(method, url, json={})
                assert r.status_code == 401, (method, path, r.status_code, r.text)
                assert r.headers.get("www-authenticate") == "Bearer"
                assert isinstance(r.json()["detail"], str) and r.json()["detail"]


def test_health_is_public_and_reports_the_rig(live_server: LiveServer) -> None:
    r = httpx.get(f"{live_server.url}/api/v1/health", timeout=10)
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok" and body["database"] == "ok"
    assert body["rig_state"] in ("idle", "recording", "rollout", "estopped", "unavailable")


def test_login_token_is_one_time_and_not_an_api_token(live_server: LiveServer) -> None:
    with live_server.lab.db.session() as s:
        login = create_token(s, "login", kind=TokenKind.login)
    with live_server.client(token=login) as c:
        r = c.get("/api/v1/rig")
        assert r.status_code == 401 and "login" in r.json()["detail"]
        r = c.post("/api/v1/auth/login")
        assert r.status_code == 200, r.text
        api_token = r.json()["token"]
        assert c.post("/api/v1/auth/login").status_code == 401  # used up
    with live_server.client(token=api_token) as c:
        me = c.get("/api/v1/auth/me")
        assert me.status_code == 200 and me.json()["kind"] == "api"


def test_login_url_sets_a_cookie_that_authorises(live_server: LiveServer) -> None:
    with live_server.lab.db.session() as s:
        login = create_token(s, "login", kind=TokenKind.login)
    with httpx.Client(base_url=live_server.url, timeout=10) as browser:
        r = browser.get(f"/?token={login}")
        assert r.status_code == 303
        assert "farm_token" in browser.cookies
        assert browser.get("/api/v1/rig").status_code == 200
        assert browser.get(f"/?token={login}").status_code == 401  # the URL works once


def test_tokens_are_stored_hashed(live_server: LiveServer) -> None:
    from sqlalchemy import select

    from app.db.models import ApiToken

    with live_server.lab.db.session() as s:
        rows = list(s.scalars(select(ApiToken)))
    assert rows
    for row in rows:
        assert row.token_hash != live_server.token
        assert len(row.token_hash) == 64 and live_server.token not in row.token_hash
