"""``farm serve``: the API, the dashboard and the live view, in ONE process (the runtime owns the rig).

Prints a login URL with a one-time token (``http://HOST:PORT/?token=...``) on standard output.
"""

from __future__ import annotations

import argparse
import sys
from datetime import timedelta
from typing import TYPE_CHECKING, Any

from app.cli.output import progress

if TYPE_CHECKING:
    from app.config import Settings
    from app.services.lab import Lab

#: how long the printed one-time login token stays valid
LOGIN_TOKEN_TTL = timedelta(hours=24)


def register(sub: Any) -> None:
    p = sub.add_parser("serve", help="run the API, dashboard and live view on a rig")
    p.add_argument("--rig", default=None, help="'sim', 'emulated' or a rig TOML file (default: FARM_RIG or sim)")
    p.add_argument("--host", default=None, help="bind address (default: FARM_HOST or 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="API port (default: FARM_PORT or 8000)")
    p.add_argument("--viser-port", type=int, default=None, help="live view port (default: FARM_VISER_PORT)")
    p.add_argument("--data-dir", default=None, help="data directory (default: FARM_DATA_DIR or ./data)")
    p.add_argument("--no-login-token", action="store_true", help="do not print a one-time login URL")
    p.set_defaults(handler=_serve)


def _serve(args: argparse.Namespace) -> int:
    from app.config import Settings
    from app.main import build_lab
    from farm_core.rig import load_rig_config

    overrides = {
        "rig": args.rig,
        "host": args.host,
        "port": args.port,
        "viser_port": args.viser_port,
        "data_dir": args.data_dir,
    }
    settings = Settings(**{k: v for k, v in overrides.items() if v is not None})  # app.cli.main reports a bad one
    load_rig_config(settings.rig)  # a rig file that is missing or does not parse stops here, before any write
    from farm_core.force.estimator import feats_device

    feats_device(settings.feats_device)  # CUDA that torch does not see stops here, not at every recording
    # its job workers get these settings in their environment (Settings.worker_env); an emulated rig's
    # emulators start here and stop with the lab
    lab = build_lab(settings, progress=progress)
    try:
        _serve_lab(args, settings, lab)
    finally:
        lab.stop_emulators()
        lab.db.dispose()
    return 0


def _serve_lab(args: argparse.Namespace, settings: Settings, lab: Lab) -> None:
    import uvicorn

    from app.main import create_app
    from app.services.tokens import create_token

    if not args.no_login_token:
        from app.db.base import utcnow
        from app.db.models import TokenKind

        with lab.db.session() as s:
            secret = create_token(s, "login", kind=TokenKind.login, expires_at=utcnow() + LOGIN_TOKEN_TTL)
        host = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
        sys.stdout.write(f"FARM Lab is starting; open http://{host}:{settings.port}/?token={secret}\n")
        sys.stdout.flush()
    if lab.emulators is not None:  # an emulated rig: faults typed on standard input reach its emulators
        from app.cli.emulator_console import start_emulator_console

        start_emulator_console(lab.emulators)
    app = create_app(settings, lab=lab)
    uvicorn.run(app, host=settings.host, port=settings.port, workers=1, log_level="info", access_log=False)
