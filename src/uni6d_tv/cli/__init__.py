"""The ``uni6d`` command line: ``uni6d <command> ...``.

Each command lives in its own module of this package (``uni6d_tv.cli.<command>``; what they
share is in :mod:`uni6d_tv.cli.common`), which provides ``add_parser(subparsers)``: it adds its
sub-parser, declares its options and sets ``func`` (called with the parsed arguments, returning
an exit status or None) with ``parser.set_defaults(func=...)``. A command registers by being
listed in ``COMMAND_MODULES``; modules import their heavy dependencies inside ``func`` so that
``uni6d --help`` stays fast.

Errors a user can fix (``ValueError``, ``TypeError``, ``FileNotFoundError``,
``FileExistsError``, ``IsADirectoryError``, ``ImportError``) end the command with exit status 2
and a one-line message (a message of several lines is folded into one). Faults of the run end
it with a one-line message too: Ctrl-C (``KeyboardInterrupt``) with status 130, an ``OSError``
such as a full disk (its errno name and the path) and a diverging loss (``FloatingPointError``)
with status 1. A command may set ``resume_hint`` (called with the
parsed arguments and the argument list, returning a sentence or None) to say how to continue
after such a fault. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import re
import sys
from typing import Optional, Sequence

__all__ = ["COMMAND_MODULES", "build_parser", "main"]

COMMAND_MODULES = (
    "uni6d_tv.cli.synth",
    "uni6d_tv.cli.train",
    "uni6d_tv.cli.eval",
    "uni6d_tv.cli.score",
    "uni6d_tv.cli.predict",
    "uni6d_tv.cli.export",
    "uni6d_tv.cli.check",
    "uni6d_tv.cli.demo",
)


def build_parser() -> argparse.ArgumentParser:
    """The ``uni6d`` parser with every command of ``COMMAND_MODULES``."""
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="uni6d", description="Uni6D RGB-D 6D object pose estimation on torchvision."
    )
    parser.add_argument("--version", action="version", version=f"uni6d {__version__} (uni6d_tv)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMAND_MODULES:
        importlib.import_module(module).add_parser(subparsers)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``uni6d`` with ``argv`` (default ``sys.argv[1:]``); return the exit status.

    Raises:
        SystemExit: with status 2 on bad arguments or a user-fixable error, 130 on Ctrl-C and 1
            on an ``OSError`` or a diverging loss (the one-line message goes to stderr).
    """
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    prefix = f"uni6d {args.command}"
    try:
        status = args.func(args)
    except KeyboardInterrupt:
        parser.exit(130, f"{prefix}: interrupted{_hint(args, argv)}\n")
    except (ValueError, TypeError, FileNotFoundError, FileExistsError, IsADirectoryError, ImportError) as exc:
        parser.exit(2, f"{prefix}: error: {_one_line(str(exc))}\n")
    except OSError as exc:
        parser.exit(1, f"{prefix}: error: {_one_line(_describe_os_error(exc))}{_hint(args, argv)}\n")
    except FloatingPointError as exc:
        parser.exit(1, f"{prefix}: error: {_one_line(str(exc))}\n")
    return 0 if status is None else int(status)


def _one_line(text: str) -> str:
    """``text`` with its line breaks (and the indents after them) turned into single spaces."""
    return re.sub(r"\s*\n\s*", " ", text.strip())


def _describe_os_error(exc: OSError) -> str:
    """``exc`` on one line: its message, its errno name (e.g. ``ENOSPC``) and the path it concerns."""
    name = errno.errorcode.get(exc.errno) if exc.errno is not None else None
    text = exc.strerror or str(exc)
    if name:
        text += f" ({name})"
    if exc.filename is not None:
        text += f": {exc.filename}"
    if exc.errno == errno.ENOSPC:
        text += "; free some disk space"
    return text


def _hint(args: argparse.Namespace, argv: Sequence[str]) -> str:
    hint = getattr(args, "resume_hint", None)
    sentence = hint(args, argv) if hint is not None else None
    return f"; {sentence}" if sentence else ""
