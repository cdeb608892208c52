"""``farm bench NAME``: performance benchmarks. Each lives in ``app.bench.NAME`` with
``add_arguments(parser)`` and ``run(args) -> dict``."""

from __future__ import annotations

import argparse
import importlib
from typing import Any

from app.cli.output import emit

BENCHES = ("policy", "feats", "stream", "control", "record", "sim", "api")


def register(sub: Any) -> None:
    parser = sub.add_parser("bench", help="run a benchmark; --json prints one JSON object")
    bsub = parser.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name in BENCHES:
        try:
            module = importlib.import_module(f"app.bench.{name}")
        except ModuleNotFoundError as err:
            if err.name == f"app.bench.{name}":
                continue
            raise
        p = bsub.add_parser(name, help=(module.__doc__ or name).strip().splitlines()[0])
        p.add_argument("--json", action="store_true", help="print one JSON object on standard output")
        module.add_arguments(p)
        p.set_defaults(handler=_make_handler(module))


def _make_handler(module: Any) -> Any:
    def handler(args: argparse.Namespace) -> int:
        result = module.run(args)
        emit(result, args.json)
        return 0

    return handler
