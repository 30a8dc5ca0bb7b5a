"""Scripted-expert demonstrations of one LIBERO task as a LeRobotDataset (seeded, resumable).

As with the tabletop collector (``examples/collect_demos.py``), the distractor -- one of the
task's own non-target objects -- is on the table in every demonstration, but whoever set the
scene up kept it *out of the way*: at least ``--min-object-distance`` from the object to pick
and from where it goes, and ``--min-path-distance`` from the gripper's two straight paths
(start -> object, object -> target), both measured from the object's usual place. Every
episode starts from the task's init state 0 with the object to pick moved by the scene's
seeded ``pick_jitter`` (as the PBS test does: the same scene, the same settings), so that a
policy has to find the object in the image. No code makes the trained policy fail anywhere:
whatever blind spots it has come from what the data never showed.

Images: the one camera the policy reads (``agentview``, :data:`IMAGE_SIZE` px), upright.

Run from the LIBERO venv (it needs LIBERO and the LeRobot stack: ``make setup-libero``)::

    MUJOCO_GL=egl .venv-libero/bin/python examples/libero/collect_libero_demos.py \\
        --root .pbs/libero-train/demos --episodes 50

``--resume`` continues an interrupted collection from where it stopped: the placement stream
is a pure function of ``--seed``, and ``pbs_collection.json`` (rewritten after every episode)
says how many of its draws were used.

``--measure-expert N`` runs the expert instead: N episodes with the distractor removed, over
the task's init states ``0..N-1`` (so the layout varies too), and prints the success rate.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

from pytest_pbs.sim import load_scene
from pytest_pbs.sim.libero import ensure_libero_config

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from libero_example import PICK_JITTER  # type: ignore[import-not-found]

#: The policy's camera and its image side (pixels).
CAMERA = "agentview"
IMAGE_SIZE = 64
#: Default task: libero_spatial 0, "pick up the black bowl between the plate and the ramekin
#: and place it on the plate"; its distractor is the *other* black bowl.
SUITE = "libero_spatial"
TASK_ID = 0
#: Demonstration placement rule (metres).
MIN_OBJECT_DISTANCE = 0.15
MIN_PATH_DISTANCE = 0.10
REPO_ID = "pytest-pbs/libero-demos"
META = "pbs_collection.json"


def _segment_distance(
    p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]
) -> float:
    ax, ay = a
    vx, vy = b[0] - ax, b[1] - ay
    length2 = vx * vx + vy * vy
    t = 0.0 if length2 == 0 else ((p[0] - ax) * vx + (p[1] - ay) * vy) / length2
    t = min(max(t, 0.0), 1.0)
    return math.hypot(p[0] - (ax + t * vx), p[1] - (ay + t * vy))


def task_points(scene: Any) -> dict[str, tuple[float, float]]:
    """Gripper start, object to pick (its usual place, jitter aside) and its target (xy,
    metres) in the scene's init state."""
    obs = scene.reset(None, 0)
    start = np.asarray(obs["observation.state"][:2], dtype=float)
    pick = scene.object_position(scene.pick_object)[:2] - np.asarray(scene.pick_offset)
    target = scene.object_position(scene.place_target)
    return {
        "start": (float(start[0]), float(start[1])),
        "pick": (float(pick[0]), float(pick[1])),
        "target": (float(target[0]), float(target[1])),
    }


def out_of_the_way(
    x: float,
    y: float,
    points: dict[str, tuple[float, float]],
    min_object_distance: float = MIN_OBJECT_DISTANCE,
    min_path_distance: float = MIN_PATH_DISTANCE,
) -> bool:
    """Whether a distractor at ``(x, y)`` is where the demonstrations put it (away from the task).

    Parameters
    ----------
    x, y
        Distractor position (world frame, metres).
    points
        :func:`task_points` of the scene.
    min_object_distance, min_path_distance
        Clearance from the object to pick and its target, and from the gripper's two paths.
    """
    p = (x, y)
    for name in ("pick", "target"):
        if math.dist(p, points[name]) < min_object_distance:
            return False
    if _segment_distance(p, points["start"], points["pick"]) < min_path_distance:
        return False
    return _segment_distance(p, points["pick"], points["target"]) >= min_path_distance


def demo_placements(
    scene: Any,
    seed: int,
    min_object_distance: float = MIN_OBJECT_DISTANCE,
    min_path_distance: float = MIN_PATH_DISTANCE,
) -> Iterator[tuple[float, float, int]]:
    """Endless ``(x, y, episode seed)`` draws, feasible and out of the way, uniform otherwise.

    Parameters
    ----------
    scene
        The LIBERO scene (workspace, feasibility, task objects).
    seed
        Seed of the placement stream (``numpy.random.default_rng``).
    min_object_distance, min_path_distance
        See :func:`out_of_the_way`.
    """
    points = task_points(scene)
    rng = np.random.default_rng(seed)
    ws = scene.workspace
    while True:
        x = float(rng.uniform(ws.xmin, ws.xmax))
        y = float(rng.uniform(ws.ymin, ws.ymax))
        if not out_of_the_way(x, y, points, min_object_distance, min_path_distance):
            continue
        if not scene.is_feasible(x, y):
            continue
        yield x, y, int(rng.integers(0, 2**31 - 1))


def add_rule_arguments(parser: argparse.ArgumentParser) -> None:
    """``--min-object-distance`` / ``--min-path-distance``: the demos' placement rule (metres),
    defined once for the collector, the trainer's ``collect`` / ``evaluate`` and the LIBERO
    mitigation loop's held-out check (which must use the rule the policy was trained with)."""
    parser.add_argument(
        "--min-object-distance",
        type=float,
        default=MIN_OBJECT_DISTANCE,
        help="distractor at least this far from the object to pick and its target (m)",
    )
    parser.add_argument(
        "--min-path-distance",
        type=float,
        default=MIN_PATH_DISTANCE,
        help="distractor at least this far from the gripper's two straight paths (m)",
    )


def _skip(stream: Iterator[Any], n: int) -> Iterator[Any]:
    for _ in range(n):
        next(stream)
    return stream


def collect(
    root: Path,
    episodes: int,
    seed: int = 0,
    suite: str = SUITE,
    task_id: int = TASK_ID,
    image_size: int = IMAGE_SIZE,
    min_object_distance: float = MIN_OBJECT_DISTANCE,
    min_path_distance: float = MIN_PATH_DISTANCE,
    resume: bool = False,
    repo_id: str = REPO_ID,
    pick_jitter: tuple[float, float] = PICK_JITTER,
) -> dict[str, Any]:
    """Record ``episodes`` successful expert demonstrations into a LeRobotDataset at ``root``.

    Parameters
    ----------
    root
        Dataset folder (must not exist unless ``resume``).
    episodes
        Successful episodes wanted in total.
    seed
        Seed of the placement stream (and of each episode's seed).
    suite, task_id
        The LIBERO task.
    image_size
        Side of the ``agentview`` images.
    min_object_distance, min_path_distance
        The placement rule (see :func:`out_of_the_way`).
    resume
        Continue the collection at ``root`` (same seed and rule) instead of refusing it.
    repo_id
        Local dataset name.
    pick_jitter
        The scene's jitter of the object to pick (``LiberoScene(pick_jitter=...)``).

    Returns
    -------
    dict
        The collection record also written to ``root/pbs_collection.json``.
    """
    from pytest_pbs.core.files import atomic_write_text
    from pytest_pbs.mitigation.datasets import record_episodes

    meta_path = root / META
    previous: dict[str, Any] = {}
    if resume and meta_path.is_file():
        previous = json.loads(meta_path.read_text())
        checks = (("seed", seed), ("suite", suite), ("task_id", task_id))
        for key, value in (*checks, ("pick_jitter", list(pick_jitter))):
            if previous.get(key, [0.0, 0.0] if key == "pick_jitter" else None) != value:
                raise SystemExit(f"{meta_path}: {key} is {previous.get(key)!r}, not {value!r}")
    used = int(previous.get("draws_used", 0))
    kept0 = int(previous.get("episodes", 0))
    placements: list[Any] = list(previous.get("placements", []))
    counts = {
        "failed": int(previous.get("failed", 0)),
        "rejected": int(previous.get("rejected", 0)),
    }
    scene = load_scene(
        "libero",
        suite=suite,
        task_id=task_id,
        cameras=(CAMERA,),
        image_size=image_size,
        pick_jitter=pick_jitter,
    )
    start = time.perf_counter()
    record: dict[str, Any] = {}

    def progress(kept: int, failed: int, rejected: int) -> None:
        record.update(
            repo_id=repo_id,
            suite=suite,
            task_id=task_id,
            distractor=scene.distractor,
            camera=CAMERA,
            image_size=image_size,
            seed=seed,
            pick_jitter=list(pick_jitter),
            min_object_distance=min_object_distance,
            min_path_distance=min_path_distance,
            episodes=kept0 + kept,
            failed=counts["failed"] + failed,
            rejected=counts["rejected"] + rejected,
            draws_used=used + kept + failed + rejected,
            wall_time_s=round(
                float(previous.get("wall_time_s", 0.0)) + time.perf_counter() - start, 1
            ),
            placements=placements,
        )
        atomic_write_text(meta_path, json.dumps(record, indent=1))

    class _Tracked:
        """The placement stream, remembering the draw each kept episode came from."""

        def __init__(self, stream: Iterator[tuple[float, float, int]]) -> None:
            self.stream = stream
            self.last: tuple[float, float, int] | None = None

        def __iter__(self) -> Iterator[tuple[float, float, int]]:
            for item in self.stream:
                self.last = item
                yield item

    try:
        stream = _Tracked(
            _skip(demo_placements(scene, seed, min_object_distance, min_path_distance), used)
        )
        kept_before = [0]

        def on_episode(kept: int, failed: int, rejected: int) -> None:
            if kept > kept_before[0] and stream.last is not None:
                placements.append(list(stream.last))
                kept_before[0] = kept
            progress(kept, failed, rejected)

        summary = record_episodes(
            scene,
            stream,
            root=root,
            repo_id=repo_id,
            max_episodes=max(episodes - kept0, 0),
            progress=on_episode,
            resume=resume and root.exists(),
        )
    finally:
        scene.close()
    record["frames"] = int(previous.get("frames", 0)) + summary.frames
    atomic_write_text(meta_path, json.dumps(record, indent=1))
    return record


def measure_expert(
    n: int,
    suite: str = SUITE,
    task_id: int = TASK_ID,
    pick_jitter: tuple[float, float] = (0.0, 0.0),
) -> dict[str, Any]:
    """Success of the scripted expert with the distractor removed, over init states ``0..n-1``.

    Parameters
    ----------
    n
        Episodes (init state ``i % n_states`` and seed ``i`` for episode ``i``).
    suite, task_id
        The LIBERO task.
    pick_jitter
        The scene's jitter of the object to pick.
    """
    from pytest_pbs.run.rollout import run_rollout

    scene = load_scene(
        "libero",
        suite=suite,
        task_id=task_id,
        cameras=(),
        init_state=None,
        pick_jitter=pick_jitter,
    )
    expert = scene.expert()
    start = time.perf_counter()
    cpu = time.process_time()
    try:
        outcomes = [run_rollout(scene, expert, None, seed=i) for i in range(n)]
        for i, o in enumerate(outcomes):
            print(f"init state {i}: success {o.success} in {o.steps} steps", flush=True)
    finally:
        scene.close()
    successes = sum(o.success for o in outcomes)
    return {
        "suite": suite,
        "task_id": task_id,
        "pick_jitter": list(pick_jitter),
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n,
        "errors": [o.error for o in outcomes if o.error is not None],
        "mean_steps": float(np.mean([o.steps for o in outcomes])),
        "wall_s": round(time.perf_counter() - start, 1),
        "cpu_s": round(time.process_time() - cpu, 1),
    }


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path(".pbs/libero-train/demos"))
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--suite", default=SUITE)
    parser.add_argument("--task", type=int, default=TASK_ID)
    parser.add_argument("--image-size", type=int, default=IMAGE_SIZE)
    add_rule_arguments(parser)
    parser.add_argument(
        "--pick-jitter",
        type=lambda text: tuple(float(v) for v in text.split(",")),
        default=PICK_JITTER,
        metavar="JX,JY",
        help="the scene's jitter of the object to pick (metres)",
    )
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--measure-expert", type=int, default=0, metavar="N")
    args = parser.parse_args(argv)
    # SIGTERM ends the collection like Ctrl-C: the dataset is finalised (lerobot's parquet
    # files closed) and pbs_collection.json says where --resume picks up.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    ensure_libero_config()
    if args.measure_expert:
        measured = measure_expert(args.measure_expert, args.suite, args.task, args.pick_jitter)
        print(json.dumps(measured), flush=True)
        return 0
    record = collect(
        args.root,
        args.episodes,
        args.seed,
        args.suite,
        args.task,
        args.image_size,
        args.min_object_distance,
        args.min_path_distance,
        resume=args.resume,
        pick_jitter=args.pick_jitter,
    )
    print(
        f"kept {record['episodes']} episodes ({record['frames']} frames), {record['failed']} "
        f"failed, {record['rejected']} rejected, {record['wall_time_s']} s -> {args.root}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
