"""docker-compose.yml: the API with its viser port, PostgreSQL with a health check, data volumes; and
``docker compose config`` accepts it where a compose client is installed."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]


def test_compose_file_declares_api_postgres_and_volumes() -> None:
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    api, db = doc["services"]["api"], doc["services"]["db"]
    assert {"127.0.0.1:${FARM_PORT:-8000}:8000", "127.0.0.1:${FARM_VISER_PORT:-8080}:8080"} == set(api["ports"])
    assert api["environment"]["FARM_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert api["depends_on"]["db"]["condition"] == "service_healthy"
    assert any(v.endswith(":/data") for v in api["volumes"])
    assert "pg_isready" in " ".join(db["healthcheck"]["test"])
    assert set(doc["volumes"]) >= {"farm-data", "farm-db"}
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert 'CMD ["farm", "serve"]' in dockerfile and "EXPOSE 8000 8080" in dockerfile


def _compose_command() -> list[str] | None:
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        return [docker, "compose"]
    legacy = shutil.which("docker-compose")
    return [legacy] if legacy else None


def test_docker_compose_config_accepts_it() -> None:
    cmd = _compose_command()
    if cmd is None:
        pytest.skip("no compose client here (neither `docker compose` nor `docker-compose`)")
    r = subprocess.run([*cmd, "-f", str(ROOT / "docker-compose.yml"), "config"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "pg_isready" in r.stdout
