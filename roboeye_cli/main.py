"""``roboeye``: parse the command line, run the command, turn a user error into one line."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Iterable
from importlib import import_module

from roboeye.errors import RoboEyeError

MODULE_OF_COMMAND = {  # command -> the roboeye_cli module that defines it
    "index": "index",
    "gate": "gate",
    "bundle": "bundle",
    "eval": "evaluate",
    "identify": "identify",
    "serve": "serve",
    "feedback": "feedback",
    "demo": "data",
    "protocol": "data",
    "parity": "models",
    "train": "models",
}


def build_parser(commands: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """The parser of ``commands`` (default: all). Building only the one being run keeps a client
    command from importing model code it does not use."""
    description = "RoboEye: offline jobs, services and clients"
    parser = argparse.ArgumentParser(prog="roboeye", description=description)
    parser.add_argument("--log-level", default="WARNING", help="Python logging level (DEBUG, INFO, ...)")
    subcommands = parser.add_subparsers(dest="command", required=True)
    wanted = MODULE_OF_COMMAND if commands is None else commands
    for module in dict.fromkeys(MODULE_OF_COMMAND[c] for c in wanted):
        import_module(f"roboeye_cli.{module}").add_commands(subcommands)
    return parser


def _command(argv: list[str]) -> str | None:
    first = argparse.ArgumentParser(add_help=False)
    first.add_argument("--log-level")
    first.add_argument("command", nargs="?")
    known, _ = first.parse_known_args(argv)
    return known.command if known.command in MODULE_OF_COMMAND else None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command(argv)
    args = build_parser(None if command is None else [command]).parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    import grpc  # light; every client command can meet a status from a service

    try:
        return args.func(args)
    except (RoboEyeError, ValueError) as exc:
        print(f"roboeye: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file named on the command line or in a CSV it names: missing, unreadable
        if exc.filename is None:  # not about a file: a fault, not the user's input
            raise
        print(f"roboeye: error: {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    except grpc.RpcError as exc:  # a service's answer: its status code and message, on one line
        print(f"roboeye: {exc.code().name}: {exc.details()}", file=sys.stderr)
        return 1
