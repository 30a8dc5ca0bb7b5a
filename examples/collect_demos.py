"""Collect scripted-expert demonstrations of the bundled scene as a LeRobotDataset.

The data is collected the way real data collection usually goes: the orange look-alike cube is
on the table in every demonstration, but whoever set the scene up kept it *out of the way* --
at least ``--min-target-distance`` from the red cube's nominal place and ``--min-path-distance``
from the gripper's two straight paths (start -> cube, cube -> bowl). Nothing else differs, and
no code makes the trained policy fail anywhere: whatever blind spots it has come from what the
data never showed.

Usage::

    MUJOCO_GL=egl python examples/collect_demos.py --root .pbs/demos --episodes 400
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

from pytest_pbs.mitigation.datasets import RecordSummary, record_episodes
from pytest_pbs.sim import load_scene
from pytest_pbs.sim.tabletop import TabletopLayout, TabletopScene

#: Image side (pixels) of the bundled policy's front camera.
IMAGE_SIZE = 64
#: Defaults of the demonstration placement rule (metres).
MIN_TARGET_DISTANCE = 0.20
MIN_PATH_DISTANCE = 0.10
#: The demonstrations keep the distractor behind this x (the strip by the robot's base).
MAX_X = -0.16


def _segment_distance(
    p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]
) -> float:
    ax, ay = a
    bx, by = b
    vx, vy = bx - ax, by - ay
    t = ((p[0] - ax) * vx + (p[1] - ay) * vy) / (vx * vx + vy * vy)
    t = min(max(t, 0.0), 1.0)
    return math.hypot(p[0] - (ax + t * vx), p[1] - (ay + t * vy))


def out_of_the_way(
    x: float,
    y: float,
    layout: TabletopLayout | None = None,
    min_target_distance: float = MIN_TARGET_DISTANCE,
    min_path_distance: float = MIN_PATH_DISTANCE,
    max_x: float | None = MAX_X,
) -> bool:
    """Whether a distractor at ``(x, y)`` is where the demonstrations put it (away from the task).

    Parameters
    ----------
    x, y
        Distractor position (world frame, metres).
    layout
        Scene geometry (nominal cube, bowl and gripper start); default the bundled scene's.
    min_target_distance, min_path_distance
        Clearance from the cube's nominal centre and from the two straight gripper paths.
    max_x
        If not ``None``, the distractor also stays at ``x <= max_x`` (behind the task, by the
        robot's base; seen from the front camera, never in front of the cube).
    """
    lay = layout if layout is not None else TabletopLayout()
    if max_x is not None and x > max_x:
        return False
    target = lay.target_xy
    home = (lay.home_xyz[0], lay.home_xyz[1])
    if math.hypot(x - target[0], y - target[1]) < min_target_distance:
        return False
    if _segment_distance((x, y), home, target) < min_path_distance:
        return False
    return _segment_distance((x, y), target, lay.bowl_xy) >= min_path_distance


def demo_placements(
    scene: TabletopScene,
    seed: int,
    min_target_distance: float = MIN_TARGET_DISTANCE,
    min_path_distance: float = MIN_PATH_DISTANCE,
    max_x: float | None = MAX_X,
) -> Iterator[tuple[float, float, int]]:
    """Endless ``(x, y, episode seed)`` draws: feasible and out of the way, uniform otherwise.

    Parameters
    ----------
    scene
        The scene (workspace and feasibility).
    seed
        Seed of the placement stream (``numpy.random.default_rng``).
    min_target_distance, min_path_distance, max_x
        See :func:`out_of_the_way`.
    """
    rng = np.random.default_rng(seed)
    ws = scene.workspace
    while True:
        x = float(rng.uniform(ws.xmin, ws.xmax))
        y = float(rng.uniform(ws.ymin, ws.ymax))
        if not out_of_the_way(x, y, scene.layout, min_target_distance, min_path_distance, max_x):
            continue
        if not scene.is_feasible(x, y):
            continue
        yield x, y, int(rng.integers(0, 2**31 - 1))


def collect(
    root: Path,
    episodes: int,
    seed: int = 0,
    image_size: int = IMAGE_SIZE,
    min_target_distance: float = MIN_TARGET_DISTANCE,
    min_path_distance: float = MIN_PATH_DISTANCE,
    repo_id: str = "pytest-pbs/tabletop-demos",
    max_x: float | None = MAX_X,
) -> RecordSummary:
    """Record ``episodes`` successful expert demonstrations into a LeRobotDataset at ``root``.

    Parameters
    ----------
    root
        Dataset folder (must not exist).
    episodes
        Successful episodes to keep.
    seed
        Seed of the placements and of every episode's scene seed.
    image_size
        Camera image side in pixels.
    min_target_distance, min_path_distance, max_x
        The placement rule (see :func:`out_of_the_way`).
    repo_id
        Local dataset name.
    """
    scene = load_scene("tabletop", image_size=image_size)
    assert isinstance(scene, TabletopScene)
    try:
        summary = record_episodes(
            scene,
            demo_placements(scene, seed, min_target_distance, min_path_distance, max_x),
            root=root,
            repo_id=repo_id,
            max_episodes=episodes,
        )
    finally:
        scene.close()
    meta = {
        "repo_id": repo_id,
        "episodes": summary.episodes_kept,
        "failed": summary.episodes_failed,
        "rejected": summary.episodes_rejected,
        "frames": summary.frames,
        "seed": seed,
        "image_size": image_size,
        "min_target_distance": min_target_distance,
        "min_path_distance": min_path_distance,
        "max_x": max_x,
        "wall_time_s": round(summary.wall_time, 1),
        "placements": summary.placements,
    }
    (root / "pbs_collection.json").write_text(json.dumps(meta, indent=1))
    return summary


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path(".pbs/demos"))
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=IMAGE_SIZE)
    parser.add_argument("--min-target-distance", type=float, default=MIN_TARGET_DISTANCE)
    parser.add_argument("--min-path-distance", type=float, default=MIN_PATH_DISTANCE)
    parser.add_argument(
        "--max-x", type=float, default=MAX_X, help="keep the distractor at x <= this (nan: off)"
    )
    args = parser.parse_args(argv)
    max_x = None if math.isnan(args.max_x) else args.max_x
    summary = collect(
        args.root,
        args.episodes,
        args.seed,
        args.image_size,
        args.min_target_distance,
        args.min_path_distance,
        max_x=max_x,
    )
    print(
        f"kept {summary.episodes_kept} episodes ({summary.frames} frames), "
        f"{summary.episodes_failed} failed, {summary.episodes_rejected} rejected, "
        f"{summary.wall_time:.1f} s -> {summary.root}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
