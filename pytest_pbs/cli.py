"""``pytest-pbs`` console script: one subcommand per module in :mod:`pytest_pbs.commands`.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``. Bad input raises :class:`~pytest_pbs.errors.PbsInputError`, which is
printed as one line on stderr with exit code 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import warnings
from collections.abc import Sequence
from typing import Any

import pytest_pbs.commands
from pytest_pbs.errors import PbsInputError, PbsMissingExtraError

#: Subcommands: every module of :mod:`pytest_pbs.commands`, listed alphabetically.
COMMANDS: tuple[str, ...] = tuple(
    sorted(m.name for m in pkgutil.iter_modules(pytest_pbs.commands.__path__))
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="pytest-pbs",
        description="Find and fix positional blind spots of robot manipulation policies.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"pytest_pbs.commands.{name}")
        sub = subparsers.add_parser(
            name,
            help=module.HELP,
            description=module.HELP,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(sub)
        sub.set_defaults(run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from pytest_pbs.results.store import PbsStoreWarning

    def show(message: Any, category: Any, *rest: Any, **options: Any) -> None:
        if issubclass(category, PbsStoreWarning):
            print(f"pytest-pbs {args.command}: warning: {message}", file=sys.stderr)
        else:
            default_show(message, category, *rest, **options)

    default_show = warnings.showwarning
    try:
        with warnings.catch_warnings():
            warnings.showwarning = show
            return int(args.run(args))
    except (PbsInputError, PbsMissingExtraError) as exc:
        print(f"pytest-pbs {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pytest-pbs {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
