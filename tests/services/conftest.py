"""Service-level fixtures: a migrated SQLite database in a temporary folder."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from app.db.session import Database, upgrade_database


@pytest.fixture()
def database(tmp_path: Path) -> Iterator[Database]:
    url = f"sqlite:///{tmp_path / 'farm.db'}"
    upgrade_database(url)
    db = Database(url)
    yield db
    db.dispose()
