"""Benchmark of ``--pbs-executor=ray``: throughput against actors, and the main job vs ``-n``.

Two measurements, each printed side by side:

- ``scaling``: the bundled policy on the bundled scene, every cell of a ``G x G`` grid at K
  rollouts, submitted to a local loopback Ray cluster through
  :class:`pytest_pbs.run.executors.ray_executor.RayExecutor` with 1, 2, ... actors. Each count runs
  the job twice on the same actors and times the second (actors warm: scene and policy
  built); throughput is rollouts per second, printed with its ratio to linear scaling
  ``thr(n) / (n * thr(1))``.
- ``main``: the bundled example, ``pytest examples/ --pbs-k=K`` at ``-n W`` and at
  ``--pbs-executor=ray --pbs-ray-address=local`` (fresh processes, interpreter start, Ray
  start, analysis and report files included), interleaved ``--repeats`` times; it prints the
  wall-time ratio ray / ``-n W`` and checks that both wrote the same rollouts (cell table
  rollout by rollout).

Beside every wall time: the CPU time (user + system) of the process tree (sampled from
``psutil`` every 0.2 s, so Ray's raylet and workers count too), and the machine's load
average before and after, since a shared machine shows as wall >> CPU / cores.

Usage::

    MUJOCO_GL=egl python benchmarks/ray_scaling.py                    # both, K = 2
    python benchmarks/ray_scaling.py --parts scaling --actors 1,2,4,8,16 --grid 7 --k 4
    python benchmarks/ray_scaling.py --parts main --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from functools import partial
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = REPO / "examples" / "checkpoints" / "act_tabletop"
IMAGE_SIZE = 64


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


class TreeCpu:
    """CPU seconds (user + system) of a process and every descendant, sampled in a thread."""

    def __init__(self, pid: int) -> None:
        import psutil

        self._psutil = psutil
        self._root = psutil.Process(pid)
        self._seen: dict[int, float] = {}
        self._sample()
        self._start = dict(self._seen)  # CPU already spent when the meter started
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        psutil = self._psutil
        try:
            procs = [self._root, *self._root.children(recursive=True)]
        except psutil.Error:
            return
        for proc in procs:
            try:
                times = proc.cpu_times()
            except psutil.Error:
                continue
            self._seen[proc.pid] = times.user + times.system

    def _run(self) -> None:
        while not self._stop.wait(0.2):
            self._sample()

    def stop(self) -> float:
        """Stop sampling; the CPU seconds every process spent since the meter started."""
        self._sample()
        self._stop.set()
        self._thread.join()
        return sum(cpu - self._start.get(pid, 0.0) for pid, cpu in self._seen.items())


def scaling(actor_counts: list[int], grid_n: int, k: int, seed: int, batch: int) -> None:
    """Throughput of the executor with each actor count (warm actors, second of two runs)."""
    from pytest_pbs.core.seeding import cell_positions
    from pytest_pbs.core.workspace import Grid
    from pytest_pbs.policies.lerobot_policy import load_policy
    from pytest_pbs.run.executors import CellWork, ExecutorSettings
    from pytest_pbs.run.executors.ray_executor import LOOPBACK_ENV, RayExecutor
    from pytest_pbs.run.rollout import rollout_jobs
    from pytest_pbs.sim import load_scene

    os.environ.setdefault(LOOPBACK_ENV, "0")
    import ray

    feasibility = load_scene("tabletop", cameras=())
    grid = Grid(feasibility.workspace, grid_n)
    works = [
        CellWork(
            "scaling",
            row,
            col,
            "distractor",
            tuple(rollout_jobs(cell_positions(grid, row, col, k, seed, feasibility.is_feasible))),
        )
        for row, col in grid.cells()
    ]
    n_rollouts = sum(len(w.jobs) for w in works)
    scene = partial(load_scene, "tabletop", image_size=IMAGE_SIZE)
    policy = partial(load_policy, str(CHECKPOINT), num_threads=1)
    temp = REPO / ".pbs" / "ray"
    temp.mkdir(parents=True, exist_ok=True)
    ray.init(
        num_cpus=max(actor_counts),
        _node_ip_address="127.0.0.1",
        include_dashboard=False,
        _temp_dir=str(temp),
        log_to_driver=False,
    )
    rows = []
    try:
        for n in actor_counts:
            settings = ExecutorSettings("ray", "local", 1.0, 0.0, n)
            executor = RayExecutor(settings)
            try:
                times = []
                cpus = []
                for attempt in range(2):
                    tag = f"scaling-{n}-{attempt}"
                    job = [CellWork(tag, w.row, w.col, w.arm, w.jobs) for w in works]
                    meter = TreeCpu(os.getpid())
                    t0 = time.perf_counter()
                    for work in job:
                        executor.run_cell(work, scene, policy, None, batch, lambda key, j=job: j)
                    times.append(time.perf_counter() - t0)
                    cpus.append(meter.stop())
            finally:
                executor.close()
            rows.append((n, times[0], times[1], cpus[1], n_rollouts / times[1]))
            print(
                f"  actors {n:2d}: cold {times[0]:7.1f} s, warm {times[1]:7.1f} s "
                f"(CPU {cpus[1]:7.1f} s), {n_rollouts / times[1]:6.2f} rollouts/s",
                flush=True,
            )
    finally:
        ray.shutdown()
    base = rows[0][4] / rows[0][0]
    print(f"\nscaling: grid {grid_n}x{grid_n}, K={k}, B={batch}, {n_rollouts} rollouts per run")
    print("  actors  warm wall s  CPU s  rollouts/s  speed-up  ratio to linear")
    for n, _cold, warm, cpu, thr in rows:
        print(
            f"  {n:6d}  {warm:11.1f}  {cpu:5.1f}  {thr:10.2f}  {thr / rows[0][4]:8.2f}x"
            f"  {thr / (n * base):15.2f}"
        )


def _pytest(args: list[str], out: Path) -> tuple[float, float]:
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    command = [sys.executable, "-m", "pytest", "examples/", "-q", "-p", "no:cacheprovider"]
    command += [*args, f"--pbs-report={out}"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    meter = TreeCpu(proc.pid)
    stdout, _ = proc.communicate()
    wall = time.perf_counter() - t0
    cpu = meter.stop()
    if proc.returncode not in (0, 1):
        raise SystemExit(f"{' '.join(command)} exited {proc.returncode}:\n{stdout[-3000:]}")
    return wall, cpu


def _rollouts(out: Path) -> list[tuple[Any, ...]]:
    (path,) = out.glob("*.rollouts.jsonl")
    rows = [json.loads(line) for line in path.read_text().splitlines()[1:]]
    return sorted(
        (r["cell"][0], r["cell"][1], r["k"], r["seed"], r["failed"], r.get("error"), r.get("steps"))
        for r in rows
    )


def main_job(k: int, workers: int, repeats: int, seed: int) -> None:
    """The bundled example at K under ``-n W`` and under the local Ray executor."""
    modes = {
        f"-n {workers}": ["-n", str(workers)],
        "ray local": ["-p", "no:xdist", "--pbs-executor=ray", "--pbs-ray-address=local"],
    }
    common = [f"--pbs-k={k}", f"--pbs-seed={seed}"]
    walls: dict[str, list[float]] = {m: [] for m in modes}
    cpus: dict[str, list[float]] = {m: [] for m in modes}
    tables: dict[str, list[Any]] = {}
    with tempfile.TemporaryDirectory(prefix="pbs-ray-bench-", dir=REPO / ".pbs") as tmp:
        for repeat in range(repeats):
            for mode, args in modes.items():
                out = Path(tmp) / f"{mode.replace(' ', '')}-{repeat}"
                before = _load()
                wall, cpu = _pytest([*args, *common], out)
                walls[mode].append(wall)
                cpus[mode].append(cpu)
                tables.setdefault(mode, _rollouts(out))
                same = _rollouts(out) == tables[next(iter(modes))]
                print(
                    f"  {mode:10s} run {repeat + 1}: wall {wall:6.1f} s, CPU {cpu:6.1f} s, "
                    f"load {before} -> {_load()}, same rollouts as -n {workers}: {same}",
                    flush=True,
                )
    first, ray_mode = modes
    n_rollouts = len(tables[first])
    print(f"\nmain job: examples/ at K={k} ({n_rollouts} rollouts), {repeats} repeat(s), medians")
    print("  mode        wall s   CPU s")
    for mode in modes:
        print(
            f"  {mode:10s}  {statistics.median(walls[mode]):6.1f}  "
            f"{statistics.median(cpus[mode]):6.1f}"
        )
    ratio = statistics.median(walls[ray_mode]) / statistics.median(walls[first])
    print(f"  wall ratio ray / {first}: {ratio:.2f}x (target <= 1.3x)")
    print(f"  same cell table rollout by rollout: {tables[ray_mode] == tables[first]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", default="scaling,main")
    parser.add_argument("--actors", default="1,2", help="actor counts of the scaling part")
    parser.add_argument("--grid", type=int, default=4, help="grid side of the scaling part")
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2, help="-n W of the main part")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    parts = args.parts.split(",")
    print(f"load average (1, 5, 15 min): {_load()}; {os.cpu_count()} cores")
    if "scaling" in parts:
        scaling([int(n) for n in args.actors.split(",")], args.grid, args.k, args.seed, args.batch)
    if "main" in parts:
        main_job(args.k, args.workers, args.repeats, args.seed)
    print(f"load average at the end: {_load()}")


if __name__ == "__main__":
    main()
