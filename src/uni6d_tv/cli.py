"""The ``uni6d`` command line: ``uni6d <command> ...``.

Each command lives in its own module, which provides ``add_parser(subparsers)``: it adds its
sub-parser, declares its options and sets ``func`` (called with the parsed arguments, returning
an exit status or None) with ``parser.set_defaults(func=...)``. A command registers by being
listed in ``COMMAND_MODULES``; modules import their heavy dependencies inside ``func`` so that
``uni6d --help`` stays fast.

Errors a user can fix (``ValueError``, ``FileNotFoundError``, ``FileExistsError``,
``ImportError``) end the command with exit status 2 and a one-line message; anything else is a
bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Optional, Sequence

__all__ = ["COMMAND_MODULES", "build_parser", "main"]

COMMAND_MODULES = (
    "uni6d_tv.synth.command",
    "uni6d_tv.engine.train_command",
    "uni6d_tv.engine.eval_command",
    "uni6d_tv.engine.predict_command",
    "uni6d_tv.engine.export_command",
    "uni6d_tv.demo",
)


def build_parser() -> argparse.ArgumentParser:
    """The ``uni6d`` parser with every command of ``COMMAND_MODULES``."""
    parser = argparse.ArgumentParser(
        prog="uni6d", description="Uni6D RGB-D 6D object pose estimation on torchvision."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMAND_MODULES:
        importlib.import_module(module).add_parser(subparsers)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``uni6d`` with ``argv`` (default ``sys.argv[1:]``); return the exit status.

    Raises:
        SystemExit: with status 2 on bad arguments or a user-fixable error (the message goes to
            stderr), as argparse does.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError, ImportError) as exc:
        parser.exit(2, f"uni6d {args.command}: error: {exc}\n")
    return 0 if status is None else int(status)


if __name__ == "__main__":
    sys.exit(main())
