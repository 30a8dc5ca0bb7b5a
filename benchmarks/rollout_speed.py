"""Control-step and rollout speed of the native tabletop scene against the raw MuJoCo floor.

Prints, side by side on this machine: one scene control step with one camera render (physics
plus rendering, through ``TabletopScene.step``), the same model driven by raw
``mj_step(nstep=substeps)`` plus ``Renderer.render`` (the floor), their ratio, and expert
rollouts per second, one at a time and ``--batch`` scenes in lockstep (``run_rollouts`` with
per-slot experts: the runner's own cost, since the expert has no forward pass to share). Run
on one core for the numbers the targets refer to::

    taskset -c 0 python benchmarks/rollout_speed.py [--steps 2000] [--rollouts 50] [--batch 8]
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from pytest_pbs.run.rollout import RolloutJob, run_rollout, run_rollouts
from pytest_pbs.sim.expert import SceneExperts
from pytest_pbs.sim.tabletop import SUBSTEPS, TabletopScene


def scene_step_ms(scene: TabletopScene, steps: int) -> float:
    """Median over 5 blocks of the ms per ``scene.step`` (expert actions, camera on)."""
    expert = scene.expert()
    blocks = []
    per_block = max(1, steps // 5)
    for block in range(5):
        obs = scene.reset((0.15, 0.2), seed=block)
        expert.reset()
        elapsed = 0.0
        done_steps = 0
        while done_steps < per_block:
            action = expert.select_action(obs)
            t0 = time.perf_counter()
            obs, done = scene.step(action)
            elapsed += time.perf_counter() - t0
            done_steps += 1
            if done:
                obs = scene.reset((0.15, 0.2), seed=block + 100 * done_steps)
                expert.reset()
        blocks.append(elapsed / per_block * 1e3)
    return statistics.median(blocks)


def raw_floor_ms(scene: TabletopScene, steps: int) -> tuple[float, float, float]:
    """Median ms per (mj_step x SUBSTEPS + one render) of the same model, and its two parts.

    The floor replays the controls the expert produced in the scene, from the same start
    state, so both sides simulate the same contacts.
    """
    model = scene.model
    renderer = mujoco.Renderer(model, scene.image_size, scene.image_size)
    camera = scene.camera_names[0]
    expert = scene.expert()
    per_block = max(1, steps // 5)
    totals, physics, render = [], [], []
    for block in range(5):
        episodes: list[tuple[mujoco.MjData, list[np.ndarray]]] = []
        recorded = 0
        while recorded < per_block:
            obs = scene.reset((0.15, 0.2), seed=block + 100 * recorded)
            expert.reset()
            start = copy.copy(scene.data)
            controls: list[np.ndarray] = []
            done = False
            while not done and recorded < per_block:
                obs, done = scene.step(expert.select_action(obs))
                controls.append(scene.data.ctrl.copy())
                recorded += 1
            episodes.append((start, controls))
        tp = tr = 0.0
        for start, controls in episodes:
            data = copy.copy(start)
            for ctrl in controls:
                t0 = time.perf_counter()
                data.ctrl[:] = ctrl
                mujoco.mj_step(model, data, nstep=SUBSTEPS)
                t1 = time.perf_counter()
                renderer.update_scene(data, camera=camera)
                renderer.render()
                t2 = time.perf_counter()
                tp += t1 - t0
                tr += t2 - t1
        physics.append(tp / per_block * 1e3)
        render.append(tr / per_block * 1e3)
        totals.append((tp + tr) / per_block * 1e3)
    renderer.close()
    return statistics.median(totals), statistics.median(physics), statistics.median(render)


def rollouts_per_second(scene: TabletopScene, n: int) -> tuple[float, float, float]:
    """Expert rollouts per second, mean steps per rollout, and success rate."""
    expert = scene.expert()
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    steps, successes = 0, 0
    for seed in range(n):
        while True:
            x = float(rng.uniform(scene.workspace.xmin, scene.workspace.xmax))
            y = float(rng.uniform(scene.workspace.ymin, scene.workspace.ymax))
            if scene.is_feasible(x, y):
                break
        result = run_rollout(scene, expert, (x, y), seed=seed)
        steps += result.steps
        successes += result.success
    elapsed = time.perf_counter() - t0
    return n / elapsed, steps / n, successes / n


def _feasible_jobs(scene: TabletopScene, n: int) -> list[RolloutJob]:
    rng = np.random.default_rng(0)
    jobs = []
    for seed in range(n):
        while True:
            x = float(rng.uniform(scene.workspace.xmin, scene.workspace.xmax))
            y = float(rng.uniform(scene.workspace.ymin, scene.workspace.ymax))
            if scene.is_feasible(x, y):
                break
        jobs.append(RolloutJob((x, y), seed))
    return jobs


def batched_rollouts_per_second(scenes: list[TabletopScene], n: int) -> tuple[float, float, bool]:
    """Expert rollouts per second with ``len(scenes)`` in lockstep, one at a time for the same
    jobs (interleaved: B = 1, B, B = 1, B), and whether both gave the same outcomes."""
    jobs = _feasible_jobs(scenes[0], n)
    times: dict[int, list[float]] = {1: [], len(scenes): []}
    outcomes: dict[int, list[tuple[bool, int]]] = {}
    for _ in range(2):
        for b in (1, len(scenes)):
            t0 = time.perf_counter()
            results = run_rollouts(scenes[:b], SceneExperts(), jobs)
            times[b].append(time.perf_counter() - t0)
            outcomes[b] = [(r.failed, r.steps) for r in results]
    one, many = min(times[1]), min(times[len(scenes)])
    return n / one, n / many, outcomes[1] == outcomes[len(scenes)]


def main() -> None:
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="control steps to time")
    parser.add_argument("--rollouts", type=int, default=50, help="expert rollouts to time")
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--batch", type=int, default=8, help="scenes in lockstep")
    args = parser.parse_args()

    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    scene = TabletopScene(image_size=args.image_size)
    t0 = time.perf_counter()
    for _ in range(200):
        scene.is_feasible(0.1, 0.0)
    feasible_ms = (time.perf_counter() - t0) / 200 * 1e3
    step_ms = scene_step_ms(scene, args.steps)
    floor_ms, floor_physics, floor_render = raw_floor_ms(scene, args.steps)
    rps, mean_steps, success = rollouts_per_second(scene, args.rollouts)
    lockstep = [scene] + [TabletopScene(image_size=args.image_size) for _ in range(args.batch - 1)]
    rps_one, rps_many, same = batched_rollouts_per_second(lockstep, args.rollouts)
    for other in lockstep:
        other.close()

    gl = os.environ.get("MUJOCO_GL")
    lp = os.environ.get("LP_NUM_THREADS")
    print(f"tabletop benchmark  MUJOCO_GL={gl}  LP_NUM_THREADS={lp}  cores={cores}")
    if len(cores) != 1:
        print("  (not pinned to one core: run under `taskset -c 0` for the 1-core targets)")
    print(
        f"  camera {args.image_size}x{args.image_size}, {SUBSTEPS} physics steps per control step"
    )
    rows = [
        ("scene control step (physics + render)", f"{step_ms:.3f} ms", "target <= 2 ms"),
        (
            "raw mj_step x substeps + render (floor)",
            f"{floor_ms:.3f} ms",
            f"physics {floor_physics:.3f} + render {floor_render:.3f}",
        ),
        ("ratio scene / floor", f"{step_ms / floor_ms:.2f}x", "target <= 1.5x"),
        ("is_feasible (settle check)", f"{feasible_ms:.3f} ms", "target < 5 ms"),
        (
            "expert rollouts/s (random feasible placements)",
            f"{rps:.2f}",
            f"{mean_steps:.1f} steps/rollout, success {success:.0%} of {args.rollouts}",
        ),
        (
            f"expert rollouts/s, run_rollouts B = 1 vs B = {args.batch}",
            f"{rps_one:.2f} / {rps_many:.2f}",
            f"ratio {rps_many / rps_one:.2f}x (placements drawn beforehand; no forward pass to "
            f"share); same outcomes: {same}",
        ),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value, note in rows:
        print(f"  {name:<{width}}  {value:>10}  {note}")


if __name__ == "__main__":
    main()
