"""Server settings: one data directory is one lab (its database included) unless a URL says otherwise."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.config import Settings
from app.db.session import upgrade_database


def test_the_default_database_lives_in_the_data_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("FARM_DATABASE_URL", raising=False)
    monkeypatch.chdir(tmp_path)  # a server started elsewhere must not find ./data/farm.db of that place
    settings = Settings(data_dir=tmp_path / "lab")
    url = settings.resolved_database_url()
    assert url == f"sqlite:///{(tmp_path / 'lab' / 'farm.db').resolve()}"
    upgrade_database(url)
    assert (tmp_path / "lab" / "farm.db").is_file() and not (tmp_path / "data").exists()
    override = Settings(data_dir=tmp_path / "lab", database_url=f"sqlite:///{tmp_path / 'other.db'}")
    assert override.resolved_database_url() == f"sqlite:///{tmp_path / 'other.db'}"
