"""Entry point of the ``farm`` console script."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from app.jobs.events import EventWriter
from farm_core.errors import FarmError

#: subcommand modules under app.cli.commands, in help order, with their one-line help. Only the module
#: of the command being run is imported (several import torch, which takes seconds).
COMMANDS: dict[str, str] = {
    "serve": "run the API, dashboard and live view on a rig",
    "sim": "the simulated FARM tasks",
    "record": "record demonstrations into raw episodes (MCAP + episode.json)",
    "dataset": "build datasets from episodes; export to LeRobot",
    "train": "train a diffusion policy (FARM or a baseline) on a dataset",
    "eval": "evaluate a policy checkpoint on a simulated task",
    "reproduce": "run the paper's experiment in simulation (resumable)",
    "bench": "run a benchmark; --json prints one JSON object",
    "calibrate": "guided calibrations: gripper width map, hand-eye",
    "doctor": "check every configured device and say what to fix",
    "force": "FEATS force estimation and the sim-trained estimator",
    "token": "create, list or revoke API tokens",
}


def _command_of(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv`` (the first argument that is not an option), if any."""
    for arg in argv:
        if not arg.startswith("-"):
            return arg if arg in COMMANDS else None
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``farm`` parser; the full sub-parser only for the command in ``argv`` (all of them when None)."""
    parser = argparse.ArgumentParser(prog="farm", description="FARM Lab: force-aware robotic manipulation")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging on standard error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    wanted = set(COMMANDS) if argv is None else {c for c in [_command_of(argv)] if c is not None}
    for name, help_text in COMMANDS.items():
        if name in wanted:
            importlib.import_module(f"app.cli.commands.{name}").register(sub)
        else:
            sub.add_parser(name, help=help_text)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    # one line per HTTP request drowns the progress of commands that are HTTP clients
    logging.getLogger("httpx").setLevel(logging.DEBUG if args.verbose else logging.WARNING)
    handler: Callable[[argparse.Namespace], Any] = args.handler
    events = EventWriter.from_env()  # run as a job, a failure is an error event too
    try:
        rc = handler(args)
    except FarmError as err:
        events.error(err)
        sys.stderr.write(f"farm {args.command}: error: {err}\n")
        return 2
    except ValueError as err:
        from pydantic import ValidationError

        if not isinstance(err, ValidationError):
            events.error(err)
            raise
        # a setting (an option or a FARM_* variable) the server's Settings refuse
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in err.errors())
        events.error(f"bad setting (option or FARM_* variable): {problems}", kind="SettingsError")
        sys.stderr.write(f"farm {args.command}: error: bad setting (option or FARM_* variable): {problems}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        return 130
    except Exception as err:  # a bug: the traceback follows on standard error
        events.error(err)
        raise
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
