"""``pytest-pbs collect MANIFEST --out DATASET``: demonstrations at the manifest's positions."""

from __future__ import annotations

import argparse

from pytest_pbs.commands import scene_kwargs
from pytest_pbs.errors import PbsInputError

HELP = "collect scripted-expert demonstrations at a demo-collection manifest's positions"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument("manifest", metavar="MANIFEST.json", help="a <stem>.manifest.json")
    parser.add_argument("--out", required=True, metavar="DATASET_DIR", help="LeRobotDataset folder")
    parser.add_argument("--attempts", type=int, default=3, help="episodes per position (default 3)")
    parser.add_argument("--horizon", type=int, default=None, help="control steps per episode")
    parser.add_argument(
        "--scene-arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="argument of load_scene for the manifest's scene, e.g. image_size=64 (repeatable; "
        "use the policy's camera settings)",
    )


def run(args: argparse.Namespace) -> int:
    """Collect; 0 when nothing is missing afterwards, 1 when some positions yielded no success."""
    from pytest_pbs.mitigation.collect import collect_from_manifest
    from pytest_pbs.report.manifest import read_manifest

    scene = None
    if args.scene_arg:
        from pytest_pbs.sim import load_scene

        name = read_manifest(args.manifest).get("scene")
        if not name:
            raise PbsInputError(f"{args.manifest}: the manifest names no scene")
        scene = load_scene(str(name), **scene_kwargs(args.scene_arg))
    summary = collect_from_manifest(
        args.manifest, args.out, attempts=args.attempts, horizon=args.horizon, scene=scene
    )
    print(
        f"collect: {summary.collected} new demonstrations ({summary.already} already collected), "
        f"{len(summary.unsuccessful)} positions without a success, {summary.missing} still "
        f"missing; {summary.attempts} episodes in {summary.wall_time:.1f} s -> {summary.dataset}"
    )
    if summary.unsuccessful:
        print(f"collect: positions without a success: {summary.unsuccessful}")
    return 0 if summary.missing == 0 else 1
