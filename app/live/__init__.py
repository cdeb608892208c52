"""The viser live view, attached to the server's lab runtime by ``app.main`` through :func:`attach`."""

from __future__ import annotations

from typing import Any

from app.live.config import LiveViewConfig
from app.live.runtime_view import RigOnlyRuntime, RuntimeView
from app.live.view import LiveView


def attach(runtime: RuntimeView, settings: Any) -> LiveView:
    """Start the live view for ``runtime`` on ``settings.host`` (loopback by default) and ``settings.viser_port``
    (0 picks a free port; ``LiveView.port`` / ``LiveView.url`` tell which)."""
    return LiveView(
        runtime,
        LiveViewConfig(
            host=str(settings.host),
            port=int(settings.viser_port),
            resend_unchanged=bool(settings.live_resend_unchanged),
            feats_device=str(settings.feats_device),
        ),
    )


__all__ = ["LiveView", "LiveViewConfig", "RigOnlyRuntime", "attach"]
