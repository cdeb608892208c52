"""``GET /api/v1/live`` tells the dashboard where the viser view is (and that it needs a token)."""

from __future__ import annotations

import httpx

from tests.api.conftest import LiveServer


def test_live_endpoint_without_view(live_server: LiveServer, api: httpx.Client) -> None:
    # the module's server runs without the live view
    r = api.get("/api/v1/live")
    assert r.status_code == 200
    assert r.json() == {"running": False, "port": None}
    assert live_server.client(token=None).get("/api/v1/live").status_code == 401
