"""``pytest-pbs list``: the runs saved in the store (``.pbs/``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pytest_pbs.core.defaults import DEFAULT_STORE
from pytest_pbs.results.store import RunStore

HELP = "list the runs saved with --pbs-save / --pbs-autosave"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument(
        "--store", default=DEFAULT_STORE, help=f"store directory (default {DEFAULT_STORE})"
    )


def run(args: argparse.Namespace) -> int:
    """Print one line per stored run, oldest first."""
    runs = RunStore(Path(args.store)).runs()
    if not runs:
        print(f"no stored runs under {args.store}/")
        return 0
    for stored in runs:
        tests = stored.tests
        summary = ", ".join(
            f"{key}: FR {r.get('fr') if r.get('fr') is None else format(r['fr'], '.3f')}"
            f" p {r.get('scan_p')}"
            for key, r in tests.items()
        )
        print(f"{stored.id}  {stored.data.get('datetime', '')}  {summary}")
    return 0
