"""Benchmark of the main job: the bundled policy on the bundled scene, 7 x 7 grid, K = 20.

Measured side by side, each in a fresh process (interpreter start and imports included in
every wall time):

- ``raw``: a plain Python loop over exactly the rollouts the pbs test runs (same positions
  and seeds, from the core's seeding), no pytest; it reports the split of rollout time between
  physics, rendering and policy inference.
- ``pytest -n 0`` and ``pytest -n W``: ``pytest --pbs-grid=N examples/`` as ``make demo``
  runs it (analysis with 999 permutations and report files included).

Plugin overhead = ``(wall(pytest -n 0) - wall(raw)) / wall(raw)``; speed-up =
``wall(-n 0) / wall(-n W)``. Both loops must find the same failures (same seeds).

Usage::

    MUJOCO_GL=egl python benchmarks/main_job.py                # everything (about 3 jobs)
    python benchmarks/main_job.py --k 4 --modes raw,n0         # a quick look
    python benchmarks/main_job.py --repeats 3                  # interleaved, medians
"""

from __future__ import annotations

import argparse
import json
import os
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


def raw_loop(grid_n: int, k: int, seed: int, policy_path: Path) -> dict[str, Any]:
    """Run the main job's rollouts in a plain loop; return counts and the time split.

    Parameters
    ----------
    grid_n, k, seed
        Grid side, rollouts per cell and run seed (as ``--pbs-grid``, ``--pbs-k``,
        ``--pbs-seed``).
    policy_path
        LeRobot checkpoint folder.
    """
    from pytest_pbs.core.seeding import cell_positions
    from pytest_pbs.core.workspace import Grid
    from pytest_pbs.policies.lerobot_policy import load_policy
    from pytest_pbs.rollout import run_rollout
    from pytest_pbs.sim import load_scene

    start = time.perf_counter()
    feasibility = load_scene("tabletop", cameras=())
    scene = load_scene("tabletop", image_size=IMAGE_SIZE)
    policy = load_policy(policy_path, scene=scene, num_threads=1)
    grid = Grid(scene.workspace, grid_n)
    setup = time.perf_counter() - start
    totals = {"rollout": 0.0, "sim": 0.0, "render": 0.0, "policy": 0.0}
    n = failures = errors = steps = 0
    outcomes: list[list[Any]] = []
    for row in range(grid_n):
        for col in range(grid_n):
            positions = cell_positions(grid, row, col, k, seed, feasibility.is_feasible)
            for position in positions:
                result = run_rollout(scene, policy, position)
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
    other = totals["rollout"] - totals["sim"] - totals["policy"]
    return {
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


def _timed(command: list[str]) -> tuple[float, int, str]:
    start = time.perf_counter()
    proc = subprocess.run(command, cwd=REPO, capture_output=True, text=True, check=False)
    return time.perf_counter() - start, proc.returncode, proc.stdout + proc.stderr


def run_pytest(grid_n: int, k: int, seed: int, workers: int, policy: Path) -> dict[str, Any]:
    """Time ``pytest --pbs-grid=N examples/ -n W`` in a subprocess; read its report."""
    with tempfile.TemporaryDirectory() as report_dir:
        command = [
            sys.executable,
            "-m",
            "pytest",
            f"--pbs-grid={grid_n}",
            f"--pbs-k={k}",
            f"--pbs-seed={seed}",
            f"--pbs-policy={policy}",
            "examples/",
            "-n",
            str(workers),
            f"--pbs-report={report_dir}",
            "-p",
            "no:cacheprovider",
            "-q",
        ]
        wall, code, output = _timed(command)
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
        "wall_s": round(wall, 2),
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


def _raw_run(args: argparse.Namespace) -> dict[str, Any]:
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
            f"--raw-only={out}",
        ]
        wall, code, output = _timed(command)
        if code != 0:
            raise RuntimeError(f"raw loop failed:\n{output[-3000:]}")
        raw: dict[str, Any] = json.loads(out.read_text())
    raw["wall_s"] = round(wall, 2)
    raw["rollouts_per_s"] = round(raw["rollouts"] / wall, 2)
    return raw


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--k", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--policy", type=Path, default=CHECKPOINT)
    parser.add_argument("--modes", default="raw,n0,nW", help="comma list of raw, n0, nW")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument(
        "--repeats", type=int, default=1, help="interleaved runs of every mode; medians compared"
    )
    parser.add_argument("--raw-only", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.raw_only is not None:  # the child process of the raw measurement
        result = raw_loop(args.grid, args.k, args.seed, args.policy)
        args.raw_only.write_text(json.dumps(result))
        return 0

    modes = set(args.modes.split(","))
    results: dict[str, Any] = {"grid": args.grid, "k": args.k, "seed": args.seed}
    runs: dict[str, list[dict[str, Any]]] = {}
    # Alternate the modes repeat by repeat: this machine's speed drifts by 10-20% over minutes
    # (other tenants), so each mode's median over interleaved runs is compared.
    for repeat in range(1, args.repeats + 1):
        if "raw" in modes:
            raw = _raw_run(args)
            runs.setdefault("raw", []).append(raw)
            print(
                f"[{repeat}] raw loop : {raw['wall_s']:7.1f} s  {raw['rollouts']} rollouts  "
                f"{raw['rollouts_per_s']:.2f} rollouts/s  FR {raw['fr']:.3f}  "
                f"split {raw['split_fraction']}",
                flush=True,
            )
        for mode, workers in (("n0", 0), ("nW", args.workers)):
            if mode not in modes:
                continue
            res = run_pytest(args.grid, args.k, args.seed, workers, args.policy)
            res["rollouts_per_s"] = round((res["n_rollouts"] or 0) / res["wall_s"], 2)
            runs.setdefault(f"pytest_n{workers}", []).append(res)
            print(
                f"[{repeat}] pytest -n {workers}: {res['wall_s']:7.1f} s  {res['n_rollouts']} "
                f"rollouts  {res['rollouts_per_s']:.2f} rollouts/s  FR {res['fr']}  "
                f"scan p {res['scan_p']}  exit {res['exit_code']}",
                flush=True,
            )
    for key, measured in runs.items():
        ordered = sorted(measured, key=lambda r: float(r["wall_s"]))
        median = dict(ordered[(len(ordered) - 1) // 2])  # the lower one for an even count
        median["wall_s_all"] = [r["wall_s"] for r in measured]
        results[key] = median
    if args.repeats > 1:
        print(
            "medians: "
            + ", ".join(
                f"{k} {v['wall_s']:.1f} s" for k, v in results.items() if isinstance(v, dict)
            )
        )
    raw_res = results.get("raw")
    n0 = results.get("pytest_n0")
    nw = results.get(f"pytest_n{args.workers}")
    if raw_res and n0:
        overhead = (n0["wall_s"] - raw_res["wall_s"]) / raw_res["wall_s"]
        results["plugin_overhead"] = round(overhead, 4)
        same = sorted(map(tuple, raw_res["outcomes"])) == sorted(map(tuple, n0["outcomes"]))
        results["same_outcomes_raw_vs_pytest"] = same
        print(f"plugin overhead (pytest -n 0 vs raw loop): {overhead:+.1%}; same outcomes: {same}")
        visual = float(n0.get("timings", {}).get("visual_reports_s", 0.0))
        if visual:
            # The raw loop writes no HTML / heatmaps / manifest / placement guide.
            bare = (n0["wall_s"] - visual - raw_res["wall_s"]) / raw_res["wall_s"]
            results["plugin_overhead_without_visual_reports"] = round(bare, 4)
            print(
                f"  of which HTML, heatmaps, manifest and placement guide: {visual:.1f} s; "
                f"overhead without them: {bare:+.1%}"
            )
    if n0 and nw and args.workers:
        speedup = n0["wall_s"] / nw["wall_s"]
        results["speedup"] = round(speedup, 3)
        same = sorted(map(tuple, n0["outcomes"])) == sorted(map(tuple, nw["outcomes"]))
        results["same_outcomes_n0_vs_nW"] = same
        print(f"speed-up -n {args.workers} vs -n 0: {speedup:.2f}x; same outcomes: {same}")
    if args.json is not None:
        for key in ("raw", "pytest_n0", f"pytest_n{args.workers}"):
            if key in results:
                results[key].pop("outcomes", None)
        results["repeats"] = args.repeats
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
