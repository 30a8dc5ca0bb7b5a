"""Speed and memory of the window scan and of ``analyze`` on large logs, before vs after.

Part 1 times ``window_scan`` (7x7 grid, K = 20, R = 999, W = 3 and W = 1) against the kept
brute-force implementation ``tests/unit/reference_scan.py`` (N^4 window matrix, an R x n
label array), interleaved repeats, median wall time and peak traced memory (tracemalloc).

Part 2 runs ``pytest-pbs analyze`` on synthetic rollout logs (test double: uniform points,
Bernoulli(0.15) outcomes, a 2x2 blind spot at 0.45) at grid 14 in a fresh process per run and
reports its wall time, CPU time and peak RSS (``resource.getrusage`` of the child). With
``--before-src DIR`` (a checkout of the code before the change) each size is also run with
that code, side by side; sizes above ``--before-max`` lines are skipped for it (it needs
about 19 GB at 10^6 lines).

A script, not a test: it asserts nothing about time.

    python benchmarks/scan_speed.py [--repeats 5] [--lines 100000,1000000]
        [--before-src DIR] [--before-max 200000]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from pytest_pbs.core.stats.selection import window_scan

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "unit"))


def synthetic_failure_field(
    n: int, k: int, rate: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Test double: ``k`` Bernoulli(``rate``) rollouts per cell; flat cell index and labels."""
    cells = np.repeat(np.arange(n * n), k)
    return cells, rng.random(cells.size) < rate


def scan_table(args: argparse.Namespace) -> None:
    """Part 1: the scan alone, new vs reference, interleaved."""
    from reference_scan import reference_window_scan

    cells, labels = synthetic_failure_field(args.grid, args.k, 0.15, np.random.default_rng(0))
    print(
        f"window_scan: {args.grid}x{args.grid} grid, K = {args.k} ({cells.size} rollouts), "
        f"R = {args.permutations}, {args.repeats} interleaved repeats"
    )
    print(f"{'W':>3} {'impl':>10} {'median ms':>10} {'min ms':>8} {'peak MiB':>9}")
    for max_window in (3, 1):
        results: dict[str, tuple[list[float], list[float]]] = {
            "before": ([], []),
            "after": ([], []),
        }
        for index in range(args.repeats + 1):
            for name, scan in (("before", reference_window_scan), ("after", window_scan)):
                tracemalloc.start()
                start = time.perf_counter()
                scan(
                    cells,
                    labels,
                    args.grid,
                    max_window=max_window,
                    permutations=args.permutations,
                    rng=np.random.default_rng([0, index]),
                )
                elapsed = (time.perf_counter() - start) * 1e3
                peak = tracemalloc.get_traced_memory()[1] / 2**20
                tracemalloc.stop()
                if index:  # the first round warms up
                    results[name][0].append(elapsed)
                    results[name][1].append(peak)
        for name, (times, peaks) in results.items():
            print(
                f"{max_window:>3} {name:>10} {statistics.median(times):>10.1f} "
                f"{min(times):>8.1f} {max(peaks):>9.1f}"
            )
        ratio = statistics.median(results["before"][0]) / statistics.median(results["after"][0])
        print(f"    before/after wall ratio {ratio:.1f}x")


def write_log(path: Path, lines: int, seed: int) -> None:
    """Test double: a rollout log of ``lines`` rollouts on [0, 1]^2 with a header."""
    rng = np.random.default_rng(seed)
    x, y = rng.random(lines), rng.random(lines)
    rate = np.where((x > 0.3) & (x < 0.45) & (y > 0.3) & (y < 0.45), 0.45, 0.15)
    failed = rng.random(lines) < rate
    with path.open("w", encoding="utf-8") as out:
        out.write(json.dumps({"header": {"workspace": [0, 1, 0, 1], "grid": 14, "seed": 0}}) + "\n")
        for xi, yi, fi in zip(x.tolist(), y.tolist(), failed.tolist(), strict=True):
            out.write(f'{{"x": {xi:.6f}, "y": {yi:.6f}, "failed": {"true" if fi else "false"}}}\n')


_CHILD = """
import resource, sys, time
start, cpu = time.perf_counter(), time.process_time()
from pytest_pbs.cli import main
code = main(["analyze", sys.argv[1], "--grid", "14", "--quiet", "--json", sys.argv[2]])
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(f"{time.perf_counter() - start:.2f} {time.process_time() - cpu:.2f} {rss:.0f} {code}")
"""


def run_analyze(src: Path, log: Path, out: Path) -> tuple[float, float, float]:
    """Wall s, CPU s and peak RSS MiB of one ``analyze`` in a fresh process on ``src``."""
    env = {**os.environ, "PYTHONPATH": str(src)}
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, str(log), str(out)],
        env=env,
        cwd=src,  # sys.path[0] of "-c" is the working directory: import the code under test
        capture_output=True,
        text=True,
        check=True,
    )
    wall, cpu, rss, _ = done.stdout.split()[-4:]
    return float(wall), float(cpu), float(rss)


def analyze_table(args: argparse.Namespace) -> None:
    """Part 2: ``analyze`` on large logs in child processes."""
    print("\npytest-pbs analyze, grid 14, R = 999, W = 3 (fresh process each run)")
    print(f"{'lines':>9} {'code':>7} {'wall s':>8} {'CPU s':>7} {'peak RSS MiB':>13}")
    with tempfile.TemporaryDirectory() as tmp:
        for lines in (int(v) for v in args.lines.split(",")):
            log = Path(tmp) / f"log{lines}.jsonl"
            write_log(log, lines, 0)
            sources = [("after", ROOT)]
            if args.before_src and lines <= args.before_max:
                sources.insert(0, ("before", Path(args.before_src)))
            for name, src in sources:
                wall, cpu, rss = run_analyze(src, log, Path(tmp) / f"{name}{lines}.json")
                print(f"{lines:>9} {name:>7} {wall:>8.2f} {cpu:>7.2f} {rss:>13.0f}")
            if args.before_src and lines > args.before_max:
                print(f"{lines:>9} {'before':>7}  skipped (above --before-max)")


def main() -> None:
    """Run both parts and print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--permutations", type=int, default=999)
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--k", type=int, default=20)
    parser.add_argument("--lines", default="100000,1000000")
    parser.add_argument("--before-src", default=None)
    parser.add_argument("--before-max", type=int, default=200_000)
    parser.add_argument("--skip-scan", action="store_true")
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    if not args.skip_scan:
        scan_table(args)
    analyze_table(args)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(f"children CPU {children.ru_utime + children.ru_stime:.1f} s in all")


if __name__ == "__main__":
    main()
