"""The ``hierface`` command line: one sub-command per user task."""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import threading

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


class Terminated(KeyboardInterrupt):
    """SIGTERM, turned into an exception so that clean-up (temporary files, workers) runs as for Ctrl-C."""


#: set by SIGTERM: a library that catches the exception and raises its own KeyboardInterrupt (scikit-learn's
#: perceptron fit, see hierface.synthesis.regress) still exits with SIGTERM's code
_terminated = threading.Event()


def _raise_terminated(signum, frame) -> None:
    _terminated.set()
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    """Run ``hierface ARGV``; returns the exit code (user errors: one line on stderr, no traceback)."""
    previous = None
    _terminated.clear()
    if threading.current_thread() is threading.main_thread():  # first, so that start-up is covered too
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return _run(argv)
    except KeyboardInterrupt as exc:
        print("hierface: interrupted; finished work has been kept", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) or _terminated.is_set() else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run(argv: list[str] | None) -> int:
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
    except OSError as exc:  # a file or folder the user named cannot be read or written (permissions, disk full ...)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"hierface: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
