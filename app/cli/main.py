"""Entry point of the ``farm`` console script."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from farm_core.errors import FarmError

#: subcommand modules under app.cli.commands, in help order
COMMAND_MODULES = (
    "serve",
    "sim",
    "record",
    "dataset",
    "train",
    "eval",
    "reproduce",
    "bench",
    "calibrate",
    "doctor",
    "force",
    "token",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="farm", description="FARM Lab: force-aware robotic manipulation")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging on standard error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"app.cli.commands.{name}")
        except ModuleNotFoundError as err:
            # a command whose module has not landed yet is simply not offered
            if err.name == f"app.cli.commands.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    # one line per HTTP request drowns the progress of commands that are HTTP clients
    logging.getLogger("httpx").setLevel(logging.DEBUG if args.verbose else logging.WARNING)
    handler: Callable[[argparse.Namespace], Any] = args.handler
    try:
        rc = handler(args)
    except FarmError as err:
        sys.stderr.write(f"farm {args.command}: error: {err}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
