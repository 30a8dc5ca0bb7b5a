"""``pytest-pbs collect MANIFEST --out DATASET``: demonstrations at the manifest's positions."""

from __future__ import annotations

import argparse

HELP = "collect scripted-expert demonstrations at a demo-collection manifest's positions"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument("manifest", metavar="MANIFEST.json", help="a <stem>.manifest.json")
    parser.add_argument("--out", required=True, metavar="DATASET_DIR", help="LeRobotDataset folder")
    parser.add_argument("--attempts", type=int, default=3, help="episodes per position (default 3)")
    parser.add_argument("--horizon", type=int, default=None, help="control steps per episode")


def run(args: argparse.Namespace) -> int:
    """Collect; 0 when nothing is missing afterwards, 1 when some positions yielded no success."""
    from pytest_pbs.mitigation.collect import collect_from_manifest

    summary = collect_from_manifest(
        args.manifest, args.out, attempts=args.attempts, horizon=args.horizon
    )
    print(
        f"collect: {summary.collected} new demonstrations ({summary.already} already collected), "
        f"{len(summary.unsuccessful)} positions without a success, {summary.missing} still "
        f"missing; {summary.attempts} episodes in {summary.wall_time:.1f} s -> {summary.dataset}"
    )
    if summary.unsuccessful:
        print(f"collect: positions without a success: {summary.unsuccessful}")
    return 0 if summary.missing == 0 else 1
