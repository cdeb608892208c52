"""Property-based requests generated from the OpenAPI schema (schemathesis): no server error (5xx)."""

from __future__ import annotations

from typing import Any, cast

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.api.conftest import LiveServer

#: examples per operation: enough to hit every parameter's edges, small enough for seconds per run
MAX_EXAMPLES = 5
STREAMING = ("/events",)


@pytest.mark.usefixtures("reset_rig")
def test_no_operation_answers_a_server_error(live_server: LiveServer) -> None:
    raw = httpx.get(f"{live_server.url}/api/v1/openapi.json", timeout=10).json()
    schema = schemathesis.openapi.from_dict(raw)
    auth = {"Authorization": f"Bearer {live_server.token}"}
    failures: list[str] = []
    checked = 0
    for result in schema.get_all_operations():
        op: Any = cast(Any, result).ok()
        if op.path.endswith(STREAMING):
            continue  # server-sent event streams do not end; covered by their own tests
        checked += 1

        _check_operation(op, live_server.url, auth, failures)
    assert checked >= 30
    assert not failures, "\n".join(failures[:20])


def _check_operation(op: Any, base_url: str, auth: dict[str, str], failures: list[str]) -> None:
    @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def run(data: st.DataObject) -> None:
        case = data.draw(op.as_strategy())
        response = case.call(base_url=base_url, headers=auth, timeout=30)
        if response.status_code >= 500 and response.status_code != 503:
            failures.append(f"{case.method} {case.formatted_path} -> {response.status_code}: {response.text[:300]}")
        if response.status_code == 503:  # the rig or a part is unavailable: must say why
            assert response.json()["detail"]

    run()
