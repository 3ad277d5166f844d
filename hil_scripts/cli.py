"""`tcu-hil` entry point: one module per subcommand (cantools style).

Each subcommand module defines ``add_parser(subparsers)`` which registers its parser and
sets ``func`` to a callable taking the parsed args and returning an exit code.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# Subcommand modules, in help order. A module that fails to import is a bug, not a user error.
SUBCOMMANDS = ["sim", "busload", "run", "bench", "review", "replay", "sweep", "tune", "diag", "xcp", "a2l", "monitor"]


class UserError(Exception):
    """Bad input from the user: printed as one line, no traceback (unless --debug)."""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line, or (``only``) the one subcommand a command line asks for:
    a subcommand's module imports its numeric and plotting stack (1-2 s of start-up each),
    and a run starts several processes through this parser."""
    parser = argparse.ArgumentParser(prog="tcu-hil", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMANDS if only is None else [only]:
        importlib.import_module(f"hil_scripts.commands.{name}").add_parser(sub)
    return parser


def requested_subcommand(argv: list[str]) -> str | None:
    """The subcommand named by argv (its first word that is not an option), if it is one of
    ours; None (build them all, for the help or argparse's error) otherwise."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in SUBCOMMANDS else None


def main(argv: list[str] | None = None) -> int:
    entry = argv is None  # this process is the command (not a caller's function call)
    argv = sys.argv[1:] if argv is None else list(argv)
    command = requested_subcommand(argv)
    if entry and not any("mf4" in a.lower() for a in argv):
        # No command reads or writes MF4 unless an argument names one (a trace, an --out,
        # --trace-format mf4; python-can picks a trace's format by its suffix, and a run
        # starts its MF4 writers as processes of their own): spare python-can's import of
        # asammdf and pandas (0.5-0.6 s). Only as the process's own entry: a caller's
        # process may want MF4 later.
        from hil_scripts.launch.without_mf4 import block
        block()
    parser = build_parser(command)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("tcu-hil: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # one clear line for the user; traceback only on request
        if args.debug or not _is_user_error(exc):
            raise
        print(f"tcu-hil {args.command}: error: {exc}", file=sys.stderr)
        return 2


def _is_user_error(exc: BaseException) -> bool:
    # Errors raised on bad input across the packages all derive from ValueError/OSError
    # with a message that already names the item; anything else is a bug and keeps its traceback.
    return isinstance(exc, (UserError, ValueError, OSError))


if __name__ == "__main__":
    sys.exit(main())
