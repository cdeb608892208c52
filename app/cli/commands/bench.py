"""``farm bench NAME``: performance benchmarks. Each lives in ``app.bench.NAME`` with
``add_arguments(parser)`` and ``run(args) -> dict``."""

from __future__ import annotations

import argparse
from typing import Any, Protocol

from app.bench import api, control, estop, feats, policy, record, sim, stream
from app.cli.output import emit


class Bench(Protocol):
    """A benchmark module."""

    __doc__: str | None

    def add_arguments(self, parser: argparse.ArgumentParser) -> None: ...

    def run(self, args: argparse.Namespace) -> dict[str, Any]: ...


BENCHES: dict[str, Bench] = {
    "policy": policy,
    "feats": feats,
    "stream": stream,
    "control": control,
    "record": record,
    "sim": sim,
    "api": api,
    "estop": estop,
}


def register(sub: Any) -> None:
    parser = sub.add_parser("bench", help="run a benchmark; --json prints one JSON object")
    bsub = parser.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name, module in BENCHES.items():
        p = bsub.add_parser(name, help=(module.__doc__ or name).strip().splitlines()[0])
        p.add_argument("--json", action="store_true", help="print one JSON object on standard output")
        module.add_arguments(p)
        p.set_defaults(handler=_make_handler(module))


def _make_handler(module: Bench) -> Any:
    def handler(args: argparse.Namespace) -> int:
        result = module.run(args)
        emit(result, args.json)
        return 0

    return handler
