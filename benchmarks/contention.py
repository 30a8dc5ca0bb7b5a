"""Benchmark: how much a rollout's parts slow down when two processes run them at once.

``-n 2`` can be at most as fast as its workers are when they share the machine. Each part of a
rollout is timed in a child process running alone, then in two children started together
(each on its own core where the machine has two), interleaved repeat by repeat:

- ``policy``: the bundled ACT's batched forward pass (``--batch`` observations, 4 by default:
  the K = 4 job's cells), ``--calls`` times;
- ``physics``: tabletop (64 px camera) control steps without images, resetting every 200;
- ``render``: control steps with the camera image, resetting every 200.

Printed per part: the child's CPU time (``time.process_time``: all its threads) alone and
beside another, medians over the repeats, and their ratio (1.00: no slow-down). Usage::

    MUJOCO_GL=egl python benchmarks/contention.py --repeats 3
    python benchmarks/contention.py --parts policy --batch 8 --calls 200
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = REPO / "examples" / "checkpoints" / "act_tabletop"
PARTS = ("policy", "physics", "render")


def run_part(part: str, batch: int, calls: int, steps: int, start_at: float) -> dict[str, float]:
    """In a child: build what ``part`` needs, wait until ``start_at`` (``time.time()``), then
    time it; wall and CPU seconds of the timed stretch."""
    import numpy as np

    from pytest_pbs.sim import load_scene

    # the bundled policy reads 64 px images; step_without_images is the tabletop's own
    scene: Any = load_scene("tabletop", image_size=64)
    observation = scene.reset(None, seed=0)
    if part == "policy":
        from pytest_pbs.policies.lerobot_policy import load_policy

        policy: Any = load_policy(str(CHECKPOINT), num_threads=1)
        observations = dict.fromkeys(range(batch), observation)

        def forward_pass() -> None:
            for slot in observations:  # an empty action queue: each slot needs a new chunk
                policy.reset_slot(slot)
            policy.select_actions(observations)

        forward_pass()  # first call (allocations, kernels) untimed

        def work() -> None:
            for _ in range(calls):
                forward_pass()

    else:
        step = scene.step if part == "render" else scene.step_without_images
        action = np.zeros(scene.action_dim)

        def work() -> None:
            for i in range(steps):
                step(action)
                if i % 200 == 199:
                    scene.reset(None, seed=i)

    while time.time() < start_at:
        time.sleep(0.001)
    wall, cpu = time.perf_counter(), time.process_time()
    work()
    return {"wall_s": time.perf_counter() - wall, "cpu_s": time.process_time() - cpu}


def _children(part: str, count: int, args: argparse.Namespace) -> list[dict[str, float]]:
    """``count`` children timing ``part`` together (their timed stretch starts at one time,
    after every child has loaded)."""
    start_at = time.time() + args.settle
    command = [
        sys.executable, __file__, "--child", part, "--batch", str(args.batch),
        "--calls", str(args.calls), "--steps", str(args.steps), "--start-at", repr(start_at),
    ]  # fmt: skip
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
    }
    procs = [
        subprocess.Popen(
            command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(count)
    ]
    results = []
    for proc in procs:
        out, err = proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"child {part} exited {proc.returncode}:\n{err[-2000:]}")
        results.append(json.loads(out.strip().splitlines()[-1]))
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--parts", default=",".join(PARTS), help="comma list of " + ", ".join(PARTS)
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=4, help="policy: observations per call")
    parser.add_argument("--calls", type=int, default=120, help="policy: forward passes timed")
    parser.add_argument("--steps", type=int, default=3000, help="physics, render: steps timed")
    parser.add_argument(
        "--settle", type=float, default=8.0,
        help="seconds from launch to the timed stretch (every child must have loaded by then)",
    )  # fmt: skip
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--start-at", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        result = run_part(args.child, args.batch, args.calls, args.steps, args.start_at)
        print(json.dumps(result))
        return 0

    parts = [p for p in args.parts.split(",") if p]
    for part in parts:
        if part not in PARTS:
            parser.error(f"unknown part {part!r} in --parts (choose from {', '.join(PARTS)})")
    print(f"{os.cpu_count()} cores; load {os.getloadavg()[0]:.1f}", flush=True)
    alone: dict[str, list[float]] = {p: [] for p in parts}
    paired: dict[str, list[float]] = {p: [] for p in parts}
    for repeat in range(1, args.repeats + 1):
        for part in parts:
            one = _children(part, 1, args)[0]
            two = _children(part, 2, args)
            alone[part].append(one["cpu_s"])
            paired[part].extend(r["cpu_s"] for r in two)
            print(
                f"[{repeat}] {part:8s} alone {one['cpu_s']:6.2f} s CPU; two at once "
                + " / ".join(f"{r['cpu_s']:.2f}" for r in two)
                + f" s  (load {os.getloadavg()[0]:.1f})",
                flush=True,
            )
    print(f"\nmedians over {args.repeats} interleaved repeat(s), CPU s of one child:")
    for part in parts:
        a, b = statistics.median(alone[part]), statistics.median(paired[part])
        print(f"  {part:8s} alone {a:6.2f}  two at once {b:6.2f}  slow-down {b / a:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
