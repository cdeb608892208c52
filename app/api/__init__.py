"""The REST API under ``/api/v1``: routers per resource, typed schemas, one error mapping."""
