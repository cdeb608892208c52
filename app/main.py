"""The ASGI app factory: ``create_app()`` wires settings, database, lab runtime, job workers and the API.

Served by ``farm serve`` with ONE uvicorn worker process (the runtime owns the rig in this process).
``/`` serves the built dashboard (``frontend/dist``) when present; ``/?token=<one-time login token>``
exchanges the login token for an API token, sets it as a cookie and redirects to ``/`` (as Jupyter does).

A live view (``app.live``, viser) attaches through the hook ``attach(runtime, settings) -> handle`` (the
handle may have ``close()``): it subscribes to runtime events and reads the rig's latest samples.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles

from app.api.deps import TOKEN_COOKIE, verify_secret
from app.api.errors import install_error_handlers
from app.api.main import API_PREFIX, api_router
from app.api.routes.auth import exchange_login_token
from app.config import Settings, get_settings
from app.db.models import TokenKind
from app.db.session import Database, upgrade_database
from app.services.default_adapters import RuntimeAdapters
from app.services.jobs import JobManager
from app.services.lab import Lab
from app.services.rig_runtime import RigRuntime
from app.services.tokens import TokenCache
from farm_core.rig import Rig, RigConfig, build_rig, load_rig_config

log = logging.getLogger(__name__)

LiveViewHook = Callable[[RigRuntime, Settings], Any]

LANDING = """<!doctype html><html><head><meta charset="utf-8"><title>FARM Lab</title></head>
<body><h1>FARM Lab</h1><p>The API is at <a href="/docs">/docs</a> ({prefix}).
The dashboard is not built (run <code>make frontend</code>).</p></body></html>"""


def default_live_view_hook() -> LiveViewHook:
    """The live view (:func:`app.live.attach`), imported when the server shows it (viser is heavy)."""
    from app.live import attach

    return attach


def rig_config(spec: str) -> RigConfig:
    """The rig the server runs: ``sim`` is the built-in simulated rig stepping in real time (the server's
    devices stream continuously, as real ones do); anything else is a rig file."""
    if spec == "sim":
        return RigConfig(name="sim", kind="sim", sim={"realtime": True})
    cfg = load_rig_config(spec)
    if cfg.kind == "sim" and "realtime" not in cfg.sim:
        cfg = cfg.model_copy(update={"sim": {**cfg.sim, "realtime": True}})
    return cfg


def build_lab(
    settings: Settings,
    adapters: RuntimeAdapters | None = None,
    migrate: bool = True,
    progress: Callable[[str], None] = log.info,
) -> Lab:
    """The lab service for ``settings`` (database migrated to head unless ``migrate`` is False).

    For an emulated rig (a rig file with ``[emulators]``) the emulators start here, ``progress`` saying
    what happens, and the lab stops them at shutdown (:meth:`Lab.stop_emulators`).
    """
    url = settings.resolved_database_url()
    if migrate:
        upgrade_database(url)
    db = Database(url)
    emulators = None
    if rig_config(settings.rig).emulators is not None:
        from app.services.emulated_rig import start_emulated_hardware

        emulators = start_emulated_hardware(rig_config(settings.rig), settings.resolved_data_dir(), progress)

    def rig_factory() -> Rig:
        # the emulated rig's devices point at the emulators started above; other rig files are read anew
        return build_rig(emulators.rig_config() if emulators is not None else rig_config(settings.rig))

    runtime = RigRuntime(rig_factory, adapters)
    jobs = JobManager(
        db,
        max_concurrent=settings.max_concurrent_jobs,
        cancel_grace_s=settings.job_cancel_grace_s,
        worker_env=settings.worker_env(),
    )
    return Lab(settings, db, runtime, jobs, emulators=emulators)


def create_app(
    settings: Settings | None = None,
    lab: Lab | None = None,
    live_view: LiveViewHook | bool | None = True,
) -> FastAPI:
    """The FastAPI app. ``lab`` overrides the service (tests); ``live_view`` False disables the hook."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        the_lab: Lab = lab if lab is not None else await run_in_threadpool(build_lab, settings)
        app.state.lab = the_lab
        await run_in_threadpool(the_lab.startup)
        hook = default_live_view_hook() if live_view is True else (live_view or None)
        handle = None
        if hook is not None:
            try:
                handle = hook(the_lab.runtime, settings)
            except Exception:
                log.exception("the live view failed to start; the API runs without it")
        app.state.live_view = handle
        try:
            yield
        finally:
            if handle is not None and hasattr(handle, "close"):
                try:
                    handle.close()
                except Exception:
                    log.exception("closing the live view failed")
            await run_in_threadpool(the_lab.shutdown)
            if lab is None:
                the_lab.db.dispose()

    app = FastAPI(
        title="FARM Lab",
        summary="Record tactile demonstrations, build datasets, train FARM policies, deploy and evaluate them.",
        version="0.1.0",
        openapi_url=f"{API_PREFIX}/openapi.json",
        lifespan=lifespan,
    )
    app.state.token_cache = TokenCache(settings.token_cache_s)
    app.state.settings = settings
    install_error_handlers(app)
    app.include_router(api_router, prefix=API_PREFIX)
    _mount_dashboard(app, settings.dashboard_dir)
    return app


def _mount_dashboard(app: FastAPI, dist: Path) -> None:
    index = dist / "index.html"

    @app.get("/", include_in_schema=False)
    def root(request: Request, token: str | None = None) -> Response:
        if token:
            lab: Lab = request.app.state.lab
            login = verify_secret(lab, request.app.state.token_cache, token, TokenKind.login)
            api = exchange_login_token(lab, login)
            response = RedirectResponse("/", status_code=303)
            response.set_cookie(TOKEN_COOKIE, api.token, httponly=True, samesite="strict", max_age=30 * 24 * 3600)
            return response
        if index.is_file():
            return FileResponse(index)
        return HTMLResponse(LANDING.format(prefix=API_PREFIX))

    if dist.is_dir():
        app.mount("/", StaticFiles(directory=dist, html=True, check_dir=False), name="dashboard")
