"""Benchmarks behind ``farm bench``; each module has ``add_arguments(parser)`` and ``run(args) -> dict``."""
