"""Server-side services: the lab runtime that owns the rig, job workers, tokens, metrics."""
