"""The metadata database: SQLAlchemy 2 typed models, engine/session helpers, Alembic migrations."""

from app.db.base import Base
from app.db.session import Database, make_engine, upgrade_database

__all__ = ["Base", "Database", "make_engine", "upgrade_database"]
