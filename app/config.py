"""Server settings from ``FARM_*`` environment variables (pydantic-settings).

``FARM_DATABASE_URL`` selects the database (embedded SQLite by default, PostgreSQL with
``postgresql+psycopg://...``); bulk data lives under ``FARM_DATA_DIR``.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated

from pydantic import BeforeValidator, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

#: where the built dashboard lives (served as static files when present)
DEFAULT_DASHBOARD_DIR = Path(__file__).resolve().parents[1] / "frontend" / "dist"


class Settings(BaseSettings):
    """Everything the server process needs to start; every field is ``FARM_<NAME>`` in the environment."""

    model_config = SettingsConfigDict(env_prefix="FARM_", extra="ignore")

    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL of the metadata database (default: SQLite farm.db in the data directory)",
    )
    data_dir: Path = Field(default=Path("./data"), description="root of episodes, datasets, jobs, checkpoints, trash")
    host: str = Field(default="127.0.0.1", description="address the API binds (loopback unless told otherwise)")
    port: int = Field(default=8000, ge=0, le=65535, description="API port")
    viser_port: int = Field(default=8080, ge=0, le=65535, description="port of the viser live view")
    live_resend_unchanged: bool = Field(
        default=True,
        description="the live view sends every sample's image, also one equal to the last (LiveViewConfig)",
    )
    feats_device: Annotated[str, BeforeValidator(lambda v: str(v).strip().lower() or "auto")] = Field(
        default="auto",
        pattern=r"^(auto|cpu|cuda(:[0-9]+)?)$",
        description="torch device of the FEATS force estimator (auto: CUDA when present, else cpu; cuda; "
        "cuda:N); passed to farm_core explicitly (farm_core.force.estimator.feats_device)",
    )
    rig: str = Field(default="sim", description="'sim' for the simulated rig, or a path to a rig TOML file")
    redis_url: str | None = Field(default=None, description="optional Redis for cross-process event fan-out")
    dashboard_dir: Path = Field(default=DEFAULT_DASHBOARD_DIR, description="built dashboard served at / when present")
    connect_rig: bool = Field(default=True, description="connect the rig when the server starts")
    job_cancel_grace_s: float = Field(default=5.0, gt=0, description="seconds a cancelled worker gets before SIGKILL")
    token_cache_s: float = Field(default=5.0, ge=0, description="how long a verified token is trusted without a lookup")
    preload_policy_stack: bool = Field(
        default=True,
        description="import torch/diffusers before the simulated rig starts rendering (EGL): loading them "
        "later, while Mesa renders, can crash the process (two LLVMs)",
    )
    max_concurrent_jobs: int = Field(default=1, ge=1, description="worker processes running at the same time")
    checkpoint_import_dir: Path | None = Field(
        default=None,
        description="a folder besides the data directory whose checkpoints POST /checkpoints may register "
        "(none: only those under the data directory)",
    )
    shipped_dir: Path | None = Field(
        default=None,
        description="folder of shipped policies registered as checkpoints at start (default: the package's "
        "farm_core/policy/shipped)",
    )

    def resolved_data_dir(self) -> Path:
        """The data directory as an absolute path (created if missing)."""
        path = self.data_dir.expanduser().resolve()
        path.mkdir(parents=True, exist_ok=True)
        return path

    def resolved_database_url(self) -> str:
        """The database URL (unset: ``farm.db`` in the data directory, so that one ``FARM_DATA_DIR`` always
        means one lab); a relative SQLite path is made absolute and its folder created."""
        prefix = "sqlite:///"
        url = self.database_url or prefix + str(self.resolved_data_dir() / "farm.db")
        if url.startswith(prefix) and not url.startswith(prefix + "/") and ":memory:" not in url:
            path = Path(url[len(prefix) :]).expanduser().resolve()
            path.parent.mkdir(parents=True, exist_ok=True)
            return prefix + str(path)
        if url.startswith(prefix + "/"):
            Path(url[len(prefix) :]).parent.mkdir(parents=True, exist_ok=True)
        return url

    def worker_env(self) -> dict[str, str]:
        """The ``FARM_*`` variables a job worker (``python -m app.cli.main ...``) is started with, so that it
        sees these settings (command-line overrides of ``farm serve`` included); the server's own
        environment is never written."""
        return {
            "FARM_DATA_DIR": str(self.resolved_data_dir()),
            "FARM_DATABASE_URL": self.resolved_database_url(),
            "FARM_FEATS_DEVICE": self.feats_device,
        }


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings read from the environment once."""
    return Settings()
