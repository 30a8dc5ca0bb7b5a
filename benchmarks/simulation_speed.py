"""Time ``pytest-pbs simulate``'s engine: 100 repeats of one strategy at the paper's budget.

The paper's setting (7 x 7 grid, budget 980, Delta = 0.2) on a synthetic 14 x 14 truth map,
100 repeats per strategy, the strategies interleaved over ``--rounds``; printed side by side:
median wall and CPU seconds per strategy, and whether ``uniform`` stays under the 5 s target
(a timed assert in the tests until it moved here). A script, not a test: it asserts nothing.

    python benchmarks/simulation_speed.py [--rounds 3] [--repeats 100]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from pytest_pbs.core.simulation import simulate

from pytest_pbs.core.search import get_strategy
from pytest_pbs.core.workspace import Grid, Workspace

GRID = Grid(Workspace(-0.3, 0.3, -0.2, 0.2), 7)
#: Wall seconds that 100 repeats of ``uniform`` at budget 980 should stay under.
TARGET_S = 5.0


def synthetic_truth() -> np.ndarray:
    """Test double: 14 x 14 truth map, base 0.15, a 0.7 plateau off the cell lines."""
    truth = np.full((14, 14), 0.15)
    truth[7:11, 3:6] = 0.7
    truth[11, 4] = 0.7
    return truth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument(
        "--strategies", nargs="+", default=["uniform", "random", "adaptive", "sequential"]
    )
    args = parser.parse_args()
    truth = synthetic_truth()
    wall: dict[str, list[float]] = {name: [] for name in args.strategies}
    cpu: dict[str, list[float]] = {name: [] for name in args.strategies}
    for _ in range(args.rounds):
        for name in args.strategies:  # interleaved: machine drift hits every strategy alike
            w0, c0 = time.perf_counter(), time.process_time()
            simulate(truth, get_strategy(name), GRID, budget=980, delta=0.2, repeats=args.repeats)
            wall[name].append(time.perf_counter() - w0)
            cpu[name].append(time.process_time() - c0)
    print(f"{'strategy':>12} {'wall s':>8} {'cpu s':>8} {'x uniform':>10}")
    base = statistics.median(wall[args.strategies[0]])
    for name in args.strategies:
        w = statistics.median(wall[name])
        print(f"{name:>12} {w:8.2f} {statistics.median(cpu[name]):8.2f} {w / base:10.2f}")
    if "uniform" in wall:
        w = statistics.median(wall["uniform"])
        met = "met" if w < TARGET_S else "NOT met"
        print(f"target uniform x {args.repeats} repeats < {TARGET_S:.0f} s: {met} ({w:.2f} s)")


if __name__ == "__main__":
    main()
