"""Detection power and false-alarm rate of the scan gate, windows (W = 3) vs per-cell (W = 1).

Each run draws a synthetic failure field (test double: Bernoulli rollouts, K per cell on a
7x7 grid, base failure rate 0.15), with a planted blind spot at a random position, and counts
the runs with scan p <= alpha. W = 3 and W = 1 see the same fields (paired). Seeded and
reproducible; a script, not a test.

    python benchmarks/power.py [--runs 200] [--permutations 999] [--seed 0]

docs/method.md §3 quotes, from an independent implementation (60 runs each): 2x2 at +0.2 is
detected 37% (W = 1) vs 92% (W = 3); 1x2 at +0.25: 38% vs 63-67%; false alarms 2-5%.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass

import numpy as np

from pytest_pbs.core.stats.selection import window_scan


@dataclass(frozen=True)
class Scenario:
    """A planted blind spot: ``height x width`` cells at ``base + lift`` (no spot if lift 0)."""

    name: str
    height: int
    width: int
    lift: float


SCENARIOS = (
    Scenario("2x2 blind spot +0.20", 2, 2, 0.20),
    Scenario("1x2 blind spot +0.25", 1, 2, 0.25),
    Scenario("flat field (false alarms)", 0, 0, 0.0),
)


def synthetic_failure_field(
    scenario: Scenario, n: int, k: int, base: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Test double: flat cell index and failure labels of ``k`` rollouts per cell."""
    rates = np.full((n, n), base)
    if scenario.lift > 0:
        row = int(rng.integers(0, n - scenario.height + 1))
        col = int(rng.integers(0, n - scenario.width + 1))
        rates[row : row + scenario.height, col : col + scenario.width] += scenario.lift
    cells = np.repeat(np.arange(n * n), k)
    return cells, rng.random(cells.size) < rates.ravel()[cells]


def main() -> None:
    """Run every scenario and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="fields per scenario (>= 100)")
    parser.add_argument("--permutations", type=int, default=999)
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--k", type=int, default=20)
    parser.add_argument("--base", type=float, default=0.15)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    print(
        f"scan power: {args.grid}x{args.grid}, K = {args.k}, base FR {args.base}, "
        f"alpha {args.alpha}, R = {args.permutations}, {args.runs} runs per scenario, "
        f"seed {args.seed}"
    )
    print(f"{'scenario':<28} {'W=3 (windows)':>16} {'W=1 (per cell)':>16}")
    start = time.perf_counter()
    root = np.random.SeedSequence(args.seed)
    for scenario, scenario_seq in zip(SCENARIOS, root.spawn(len(SCENARIOS)), strict=True):
        fired = {3: 0, 1: 0}
        for run_seq in scenario_seq.spawn(args.runs):
            field_seq, perm_seq = run_seq.spawn(2)
            cells, labels = synthetic_failure_field(
                scenario, args.grid, args.k, args.base, np.random.default_rng(field_seq)
            )
            for max_window in fired:
                result = window_scan(
                    cells,
                    labels,
                    args.grid,
                    max_window=max_window,
                    permutations=args.permutations,
                    alpha=args.alpha,
                    rng=np.random.default_rng(perm_seq),
                )
                fired[max_window] += result.p_value <= args.alpha
        cells_text = []
        for max_window in (3, 1):
            rate = fired[max_window] / args.runs
            se = math.sqrt(rate * (1 - rate) / args.runs)
            cells_text.append(f"{rate:.3f} ± {se:.3f}")
        print(f"{scenario.name:<28} {cells_text[0]:>16} {cells_text[1]:>16}")
    print(f"(rate ± binomial s.e.; {time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
