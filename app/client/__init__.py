"""A typed Python client of the FARM Lab REST API (httpx)."""

from app.client.client import FarmAPIError, FarmClient

__all__ = ["FarmAPIError", "FarmClient"]
