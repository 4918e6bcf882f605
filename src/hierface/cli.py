"""The ``hierface`` command line: one sub-command per user task."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from hierface import __version__
from hierface.commands import COMMAND_MODULES
from hierface.errors import HierfaceError

log = logging.getLogger("hierface")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hierface",
        description=(
            "Turn a few minutes of video of one person speaking into a hierarchical "
            "talking head driven by speech and keyframes (after Cosker, 2005)."
        ),
    )
    parser.add_argument("--version", action="version", version=f"hierface {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _configure_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _configure_logging(args.verbose, args.quiet)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except HierfaceError as exc:
        print(f"hierface: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("hierface: interrupted; finished work has been kept", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
