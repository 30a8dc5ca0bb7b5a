"""Benchmark of the main job: the bundled policy on the bundled scene, 7 x 7 grid, K = 20.

Measured side by side, each in a fresh process (interpreter start and imports included in
every wall time):

- ``raw``: a plain Python loop over exactly the rollouts the pbs test runs (same positions
  and seeds, from the core's seeding), no pytest; it reports the split of rollout time between
  physics, rendering and policy inference.
- ``pytest -n 0`` and ``pytest -n W``: ``pytest --pbs-grid=N examples/`` as ``make demo``
  runs it (analysis with 999 permutations and report files included).
- every mode at each batch size of ``--batches`` (``--pbs-batch=B``: B scenes stepped in
  lockstep per process, one batched forward pass per step); the raw loop runs each cell's
  rollouts through :func:`pytest_pbs.rollout.run_rollouts` with B scenes.
- ``fixed``: the fixed cost, i.e. what a process pays before its first rollout: the raw child
  times its imports, scene, policy load and first rollout (``startup_s``), and
  ``pytest --pbs-grid=2 --pbs-k=1`` (4 rollouts) is timed at ``-n 0`` and ``-n W``.

Beside every wall time: the CPU time (user + system) of the process and all its children
(pytest-xdist workers included), so that a busy machine shows as wall >> CPU / cores.

Plugin overhead = ``(wall(pytest -n 0) - wall(raw)) / wall(raw)``; speed-up =
``wall(-n 0) / wall(-n W)``; batch speed-up = ``wall(B = 1) / wall(B)`` per mode. Every run
must find the same failures as the first (same seeds); across B the comparison is the FR and
the region.

Usage::

    MUJOCO_GL=egl python benchmarks/main_job.py                # everything (about 3 jobs)
    python benchmarks/main_job.py --k 4 --modes raw,n0         # a quick look
    python benchmarks/main_job.py --repeats 3                  # interleaved, medians
    python benchmarks/main_job.py --modes nW --batches 1,4,8,16
    python benchmarks/main_job.py --modes fixed
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = REPO / "examples" / "checkpoints" / "act_tabletop"
IMAGE_SIZE = 64


def raw_loop(
    grid_n: int, k: int, seed: int, policy_path: Path, batch: int = 1, launched: float = 0.0
) -> dict[str, Any]:
    """Run the main job's rollouts in a plain loop; return counts and the time split.

    Parameters
    ----------
    grid_n, k, seed
        Grid side, rollouts per cell and run seed (as ``--pbs-grid``, ``--pbs-k``,
        ``--pbs-seed``).
    policy_path
        LeRobot checkpoint folder.
    batch
        Scenes stepped in lockstep (each cell's rollouts through ``run_rollouts``).
    launched
        ``time.time()`` when the parent started this process (0: not known); the fixed
        cost before the first rollout is measured from it.
    """
    t_imports = time.perf_counter()
    from pytest_pbs.core.seeding import cell_positions
    from pytest_pbs.core.workspace import Grid
    from pytest_pbs.policies.lerobot_policy import load_policy
    from pytest_pbs.rollout import rollout_jobs, run_rollouts
    from pytest_pbs.sim import load_scene

    start = time.perf_counter()
    feasibility = load_scene("tabletop", cameras=())
    scenes = [load_scene("tabletop", image_size=IMAGE_SIZE) for _ in range(batch)]
    t_scene = time.perf_counter()
    policy = load_policy(policy_path, scene=scenes[0], num_threads=1)
    t_policy = time.perf_counter()
    grid = Grid(scenes[0].workspace, grid_n)
    setup = time.perf_counter() - start
    totals = {"rollout": 0.0, "sim": 0.0, "render": 0.0, "policy": 0.0}
    n = failures = errors = steps = 0
    outcomes: list[list[Any]] = []
    startup: dict[str, float] = {}
    for row in range(grid_n):
        for col in range(grid_n):
            positions = cell_positions(grid, row, col, k, seed, feasibility.is_feasible)
            if not startup and positions:
                now = time.perf_counter()
                startup = {
                    "imports_s": round(start - t_imports, 2),
                    "scenes_s": round(t_scene - start, 2),
                    "policy_load_s": round(t_policy - t_scene, 2),
                }
                if launched:
                    # interpreter start and the module's own imports, then the above
                    startup["to_first_rollout_s"] = round(time.time() - launched, 2)
                    startup["before_imports_s"] = round(
                        startup["to_first_rollout_s"] - (now - t_imports), 2
                    )
            for position, result in zip(
                positions, run_rollouts(scenes, policy, rollout_jobs(positions)), strict=True
            ):
                totals["rollout"] += result.wall_time
                totals["sim"] += result.sim_time
                totals["render"] += result.render_time or 0.0
                totals["policy"] += result.policy_time
                steps += result.steps
                if result.error is not None:
                    errors += 1
                    continue
                n += 1
                failures += int(result.failed)
                outcomes.append([round(position.x, 6), round(position.y, 6), result.failed])
    loop = time.perf_counter() - start
    physics = totals["sim"] - totals["render"]
    # In lockstep the rollouts' wall times overlap: the split is of the summed parts, and
    # "runner" is the rest of the loop (runner bookkeeping and drawing the positions).
    parts = totals["sim"] + totals["policy"]
    other = max(loop - setup - parts, 0.0)
    totals["rollout"] = parts + other
    return {
        "batch": batch,
        "startup_s": startup,
        "rollouts": n + errors,
        "errors": errors,
        "failures": failures,
        "fr": failures / n if n else None,
        "steps": steps,
        "setup_s": round(setup, 2),
        "in_process_s": round(loop, 2),
        "split_s": {
            "physics": round(physics, 2),
            "rendering": round(totals["render"], 2),
            "policy": round(totals["policy"], 2),
            "runner": round(other, 2),
        },
        "split_fraction": {
            name: round(value / totals["rollout"], 3)
            for name, value in (
                ("physics", physics),
                ("rendering", totals["render"]),
                ("policy", totals["policy"]),
                ("runner", other),
            )
        },
        "policy_calls_per_rollout": round(policy.inference_calls / max(n + errors, 1), 2),
        "outcomes": outcomes,
    }


def _timed(command: list[str]) -> tuple[float, float, int, str]:
    """Wall time, CPU time (user + system of the child and its waited-for descendants),
    exit code and output of ``command``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run(command, cwd=REPO, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, proc.returncode, proc.stdout + proc.stderr


def run_pytest(
    grid_n: int, k: int, seed: int, workers: int, policy: Path, batch: int = 1
) -> dict[str, Any]:
    """Time ``pytest --pbs-grid=N examples/ -n W --pbs-batch=B`` in a subprocess; read its
    report."""
    with tempfile.TemporaryDirectory() as report_dir:
        command = [
            sys.executable,
            "-m",
            "pytest",
            f"--pbs-grid={grid_n}",
            f"--pbs-k={k}",
            f"--pbs-seed={seed}",
            f"--pbs-batch={batch}",
            f"--pbs-policy={policy}",
            "examples/",
            "-n",
            str(workers),
            f"--pbs-report={report_dir}",
            "-p",
            "no:cacheprovider",
            "-q",
        ]
        wall, cpu, code, output = _timed(command)
        reports = sorted(Path(report_dir).glob("*.report.json"))
        report = json.loads(reports[0].read_text()) if reports else {}
        rollouts = sorted(Path(report_dir).glob("*.rollouts.jsonl"))
        outcomes = []
        if rollouts:
            for line in rollouts[0].read_text().splitlines():
                row = json.loads(line)
                if "failed" in row and row.get("error") is None:
                    outcomes.append([round(row["x"], 6), round(row["y"], 6), row["failed"]])
    if code not in (0, 1):
        raise RuntimeError(f"pytest -n {workers} did not complete (exit {code}):\n{output[-3000:]}")
    return {
        "workers": workers,
        "batch": batch,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "exit_code": code,
        "n_rollouts": report.get("n_rollouts"),
        "fr": report.get("fr"),
        "scan_p": report.get("scan_p"),
        "timings": report.get("timings", {}),
        "regions": [
            {"cells": r["cells"], "bounds": r["bounds"], "p_in": r["p_in"], "p_out": r["p_out"]}
            for r in report.get("regions", [])
        ],
        "outcomes": outcomes,
    }


def _raw_run(args: argparse.Namespace, batch: int) -> dict[str, Any]:
    """The raw loop in a fresh process (interpreter start and imports included)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "raw.json"
        command = [
            sys.executable,
            str(Path(__file__).resolve()),
            f"--grid={args.grid}",
            f"--k={args.k}",
            f"--seed={args.seed}",
            f"--policy={args.policy}",
            f"--batches={batch}",
            f"--raw-only={out}",
            f"--launched={time.time()!r}",
        ]
        wall, cpu, code, output = _timed(command)
        if code != 0:
            raise RuntimeError(f"raw loop failed:\n{output[-3000:]}")
        raw: dict[str, Any] = json.loads(out.read_text())
    raw["wall_s"] = round(wall, 2)
    raw["cpu_s"] = round(cpu, 2)
    raw["rollouts_per_s"] = round(raw["rollouts"] / wall, 2)
    return raw


def _median(measured: list[dict[str, Any]]) -> dict[str, Any]:
    ordered = sorted(measured, key=lambda r: float(r["wall_s"]))
    median = dict(ordered[(len(ordered) - 1) // 2])  # the lower one for an even count
    median["wall_s_all"] = [r["wall_s"] for r in measured]
    median["cpu_s_all"] = [r["cpu_s"] for r in measured]
    return median


def _same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return sorted(map(tuple, a["outcomes"])) == sorted(map(tuple, b["outcomes"]))


def _region_cells(run: dict[str, Any]) -> list[list[list[int]]]:
    return [sorted(map(list, r["cells"])) for r in run.get("regions", [])]


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--k", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--policy", type=Path, default=CHECKPOINT)
    parser.add_argument("--modes", default="raw,n0,nW", help="comma list of raw, n0, nW, fixed")
    parser.add_argument(
        "--batches", default="1", help="comma list of --pbs-batch values, e.g. 1,4,8,16"
    )
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument(
        "--repeats", type=int, default=1, help="interleaved runs of every mode; medians compared"
    )
    parser.add_argument("--raw-only", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--launched", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    batches = [int(b) for b in str(args.batches).split(",") if b]

    if args.raw_only is not None:  # the child process of the raw measurement
        result = raw_loop(args.grid, args.k, args.seed, args.policy, batches[0], args.launched)
        args.raw_only.write_text(json.dumps(result))
        return 0

    modes = set(args.modes.split(","))
    results: dict[str, Any] = {"grid": args.grid, "k": args.k, "seed": args.seed}
    runs: dict[str, list[dict[str, Any]]] = {}
    # Alternate the modes repeat by repeat: this machine's speed drifts by 10-20% over minutes
    # (other tenants), so each mode's median over interleaved runs is compared.
    for repeat in range(1, args.repeats + 1):
        if "fixed" in modes:
            for workers in (0, args.workers):
                res = run_pytest(2, 1, args.seed, workers, args.policy)
                runs.setdefault(f"fixed_n{workers}", []).append(res)
                print(
                    f"[{repeat}] fixed cost, pytest --pbs-grid=2 --pbs-k=1 -n {workers}: "
                    f"{res['wall_s']:6.1f} s wall  {res['cpu_s']:6.1f} s CPU",
                    flush=True,
                )
        for batch in batches:
            if "raw" in modes:
                raw = _raw_run(args, batch)
                runs.setdefault(f"raw_b{batch}", []).append(raw)
                print(
                    f"[{repeat}] raw loop   B={batch:<2}: {raw['wall_s']:7.1f} s wall "
                    f"{raw['cpu_s']:7.1f} s CPU  {raw['rollouts']} rollouts  "
                    f"{raw['rollouts_per_s']:.2f} rollouts/s  FR {raw['fr']:.3f}  "
                    f"split {raw['split_fraction']}  before first rollout {raw['startup_s']}",
                    flush=True,
                )
            for mode, workers in (("n0", 0), ("nW", args.workers)):
                if mode not in modes:
                    continue
                res = run_pytest(args.grid, args.k, args.seed, workers, args.policy, batch)
                res["rollouts_per_s"] = round((res["n_rollouts"] or 0) / res["wall_s"], 2)
                runs.setdefault(f"pytest_n{workers}_b{batch}", []).append(res)
                print(
                    f"[{repeat}] pytest -n {workers} B={batch:<2}: {res['wall_s']:7.1f} s wall "
                    f"{res['cpu_s']:7.1f} s CPU  {res['n_rollouts']} rollouts  "
                    f"{res['rollouts_per_s']:.2f} rollouts/s  FR {res['fr']}  "
                    f"scan p {res['scan_p']}  regions {_region_cells(res)}  "
                    f"exit {res['exit_code']}",
                    flush=True,
                )
    for key, measured in runs.items():
        results[key] = _median(measured)
    if args.repeats > 1:
        print(
            "medians: "
            + ", ".join(
                f"{k} {v['wall_s']:.1f} s" for k, v in results.items() if isinstance(v, dict)
            )
        )
    comparisons: dict[str, Any] = {}
    b0 = batches[0]
    raw_res = results.get(f"raw_b{b0}")
    n0 = results.get(f"pytest_n0_b{b0}")
    if raw_res and n0:
        overhead = (n0["wall_s"] - raw_res["wall_s"]) / raw_res["wall_s"]
        comparisons["plugin_overhead"] = round(overhead, 4)
        comparisons["same_outcomes_raw_vs_pytest"] = same = _same(raw_res, n0)
        print(f"plugin overhead (pytest -n 0 vs raw loop, B={b0}): {overhead:+.1%}; same: {same}")
        visual = float(n0.get("timings", {}).get("visual_reports_s", 0.0))
        if visual:
            # The raw loop writes no HTML / heatmaps / manifest / placement guide.
            bare = (n0["wall_s"] - visual - raw_res["wall_s"]) / raw_res["wall_s"]
            comparisons["plugin_overhead_without_visual_reports"] = round(bare, 4)
            print(
                f"  of which HTML, heatmaps, manifest and placement guide: {visual:.1f} s; "
                f"overhead without them: {bare:+.1%}"
            )
    for batch in batches:
        n0 = results.get(f"pytest_n0_b{batch}")
        nw = results.get(f"pytest_n{args.workers}_b{batch}")
        if n0 and nw and args.workers:
            speedup = n0["wall_s"] / nw["wall_s"]
            comparisons[f"speedup_nW_vs_n0_b{batch}"] = round(speedup, 3)
            same = _same(n0, nw)
            comparisons[f"same_outcomes_n0_vs_nW_b{batch}"] = same
            print(
                f"B={batch}: speed-up -n {args.workers} vs -n 0: {speedup:.2f}x wall "
                f"(CPU {n0['cpu_s']:.1f} vs {nw['cpu_s']:.1f} s); same outcomes: {same}"
            )
    for prefix in ("raw", "pytest_n0", f"pytest_n{args.workers}"):
        first = results.get(f"{prefix}_b{b0}")
        for batch in batches[1:]:
            other = results.get(f"{prefix}_b{batch}")
            if not (first and other):
                continue
            ratio = first["wall_s"] / other["wall_s"]
            d_fr = (other["fr"] or 0.0) - (first["fr"] or 0.0)
            same_region = _region_cells(first) == _region_cells(other)
            comparisons[f"{prefix}_b{batch}_vs_b{b0}"] = {
                "speedup": round(ratio, 3),
                "fr_difference": round(d_fr, 4),
                "same_region": same_region,
                "same_outcomes": _same(first, other),
            }
            print(
                f"{prefix}: B={batch} vs B={b0}: {ratio:.2f}x wall "
                f"({first['wall_s']:.1f} -> {other['wall_s']:.1f} s; CPU {first['cpu_s']:.1f} "
                f"-> {other['cpu_s']:.1f} s); FR {d_fr:+.3f}; same region: {same_region}; "
                f"same outcomes rollout by rollout: {_same(first, other)}"
            )
    results["comparisons"] = comparisons
    if args.json is not None:
        for value in results.values():
            if isinstance(value, dict):
                value.pop("outcomes", None)
        results["repeats"] = args.repeats
        results["load_average"] = os.getloadavg()
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
