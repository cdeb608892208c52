"""Token exchange: the one-time login token becomes an API token; ``/auth/me`` names the caller."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException
from sqlalchemy import update

from app.api.deps import LabDep, TokenDep, require_login_token
from app.api.errors import error_responses
from app.api.schemas import TokenOut, WhoAmI
from app.db.base import utcnow
from app.db.models import ApiToken
from app.services.tokens import VerifiedToken, create_token

router = APIRouter(prefix="/auth", tags=["auth"], responses=error_responses(401))


def exchange_login_token(lab: LabDep, login: VerifiedToken) -> TokenOut:
    """Use up the one-time login token and mint an api token named after it."""
    with lab.db.session() as s:
        # used up only if nobody else did meanwhile: two requests with one token get one API token
        claimed = s.execute(
            update(ApiToken).where(ApiToken.id == login.id, ApiToken.used_at.is_(None)).values(used_at=utcnow())
        )
        if getattr(claimed, "rowcount", 0) != 1:
            raise HTTPException(
                status_code=401,
                detail="this login token has been used already; ask for a new login URL",
                headers={"WWW-Authenticate": "Bearer"},
            )
        row = s.get(ApiToken, login.id)
        assert row is not None
        name = f"{row.name} (login)"
        secret = create_token(s, name)
    lab.audit.record(name, "auth.login", "token", login.id)
    return TokenOut(token=secret, name=name)


@router.post("/login", response_model=TokenOut, summary="exchange the one-time login token for an API token")
def login(lab: LabDep, login_token: Annotated[VerifiedToken, Depends(require_login_token)]) -> TokenOut:
    return exchange_login_token(lab, login_token)


@router.get("/me", response_model=WhoAmI, summary="the token this request used")
def me(token: TokenDep) -> WhoAmI:
    return WhoAmI(id=token.id, name=token.name, kind=token.kind)
