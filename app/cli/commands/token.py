"""``farm token create|list|revoke``: API bearer tokens (stored hashed; a secret is shown only once)."""

from __future__ import annotations

import argparse
from typing import Any

from sqlalchemy import select

from app.cli.output import emit


def register(sub: Any) -> None:
    p = sub.add_parser("token", help="create, list or revoke API tokens")
    tsub = p.add_subparsers(dest="token_command", required=True, metavar="ACTION")
    c = tsub.add_parser("create", help="create a token and print it once")
    c.add_argument("--name", default="cli", help="a name for the token (shown in the audit log)")
    c.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    c.set_defaults(handler=_create)
    ls = tsub.add_parser("list", help="list tokens (never their secrets)")
    ls.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    ls.set_defaults(handler=_list)
    rv = tsub.add_parser("revoke", help="revoke a token by id")
    rv.add_argument("id", type=int)
    rv.add_argument("--json", action="store_true", help="print one JSON object on standard output")
    rv.set_defaults(handler=_revoke)


def _database() -> Any:
    from app.config import get_settings
    from app.db.session import Database, upgrade_database

    url = get_settings().resolved_database_url()
    upgrade_database(url)
    return Database(url)


def _create(args: argparse.Namespace) -> int:
    from app.services.tokens import create_token

    db = _database()
    with db.session() as s:
        secret = create_token(s, args.name)
    db.dispose()
    emit({"name": args.name, "token": secret}, args.json)
    return 0


def _list(args: argparse.Namespace) -> int:
    from app.db.models import ApiToken

    db = _database()
    with db.session() as s:
        rows = [
            {
                "id": t.id,
                "name": t.name,
                "kind": t.kind,
                "prefix": t.prefix,
                "created_at": t.created_at.isoformat(),
                "revoked": t.revoked_at is not None,
                "used": t.used_at is not None,
            }
            for t in s.scalars(select(ApiToken).order_by(ApiToken.id))
        ]
    db.dispose()
    emit({"tokens": rows}, args.json)
    return 0


def _revoke(args: argparse.Namespace) -> int:
    from app.db.base import utcnow
    from app.db.models import ApiToken
    from farm_core.errors import ConfigurationError

    db = _database()
    with db.session() as s:
        row = s.get(ApiToken, args.id)
        if row is None:
            raise ConfigurationError(f"no token with id {args.id} (see `farm token list`)")
        row.revoked_at = row.revoked_at or utcnow()
    db.dispose()
    emit({"id": args.id, "revoked": True}, args.json)
    return 0
