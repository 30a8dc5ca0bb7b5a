"""Time ``window_scan`` at the paper's budget: 7x7 grid, K = 20 (980 rollouts), R permutations.

Prints the median wall time of several runs for W = 3 (windows) and W = 1 (per-cell scan).
A script, not a test: it asserts nothing about time.

    python benchmarks/scan_speed.py [--repeats 7] [--permutations 999] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from pytest_pbs.core.stats.selection import window_scan


def synthetic_failure_field(
    n: int, k: int, rate: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Test double: ``k`` Bernoulli(``rate``) rollouts per cell; flat cell index and labels."""
    cells = np.repeat(np.arange(n * n), k)
    return cells, rng.random(cells.size) < rate


def time_scan(
    cells: np.ndarray,
    labels: np.ndarray,
    n: int,
    max_window: int,
    permutations: int,
    repeats: int,
    seed: int,
) -> list[float]:
    """Wall times (ms) of ``repeats`` scans, after one warm-up run."""
    window_scan(
        cells,
        labels,
        n,
        max_window=max_window,
        permutations=permutations,
        rng=np.random.default_rng(seed),
    )
    times = []
    for index in range(repeats):
        rng = np.random.default_rng([seed, index])
        start = time.perf_counter()
        window_scan(cells, labels, n, max_window=max_window, permutations=permutations, rng=rng)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def main() -> None:
    """Run the benchmark and print a table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--permutations", type=int, default=999)
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--k", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cells, labels = synthetic_failure_field(
        args.grid, args.k, 0.15, np.random.default_rng(args.seed)
    )
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(
        f"window_scan: {args.grid}x{args.grid} grid, K = {args.k} ({cells.size} rollouts), "
        f"R = {args.permutations}, median of {args.repeats} runs"
    )
    print(f"{'W':>3} {'windows':>8} {'median ms':>10} {'min ms':>8} {'max ms':>8}")
    for max_window in (3, 1):
        times = time_scan(
            cells, labels, args.grid, max_window, args.permutations, args.repeats, args.seed
        )
        side = min(max_window, args.grid)
        windows = sum(
            (args.grid - h + 1) * (args.grid - w + 1)
            for h in range(1, side + 1)
            for w in range(1, side + 1)
        )
        print(
            f"{max_window:>3} {windows:>8} {statistics.median(times):>10.1f} "
            f"{min(times):>8.1f} {max(times):>8.1f}"
        )


if __name__ == "__main__":
    main()
