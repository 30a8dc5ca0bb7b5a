"""The paper's search experiments as curves: grid granularity and the budget curve.

``--experiment granularity``: F1 against the grid size N = 4 .. 10 at a fixed budget Q
(``top:M`` with ``M = round(N^2 / 7)``, the paper's 7 of 49 cells; ``mixture`` and ``refine``
size their selection themselves). ``--experiment budget``: F1 against the budget
``Q/4 .. 2Q`` on the 7 x 7 grid, per strategy. Each point is the mean F1 over the maps of
``benchmarks/maps.py`` plus the bundled policy's ground truth
(``benchmarks/data/tabletop_truth.npy``), ``--repeats`` simulated searches per map on common
random numbers. Prints the table (mean ± standard error of the per-repeat mean over maps) and
writes the PNG.

Usage::

    PYTHONPATH=. python benchmarks/search_curves.py --experiment granularity|budget \\
        [--repeats 30] [--budget 980] [--png docs/figures/<experiment>.png]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from maps import DELTA, SYNTHETIC_MAPS

from pytest_pbs.core.search import get_strategy
from pytest_pbs.core.strategy_eval import load_truth, simulate, standard_error
from pytest_pbs.core.workspace import Grid, Workspace

HERE = Path(__file__).resolve().parent
#: (label, strategy, selection); ``top`` is replaced by ``top:M`` for the grid.
STRATEGIES: tuple[tuple[str, str, str | None], ...] = (
    ("uniform top:M", "uniform", "top"),
    ("random top:M", "random", "top"),
    ("adaptive top:M", "adaptive", "top"),
    ("uniform mixture", "uniform", "mixture"),
    ("sequential mixture", "sequential", "mixture"),
    ("refine", "refine", None),
)


def curve(
    maps: dict[str, np.ndarray], n: int, budget: int, repeats: int, seed: int
) -> dict[str, tuple[float, float]]:
    """``{label: (mean F1 over maps, standard error)}`` at grid ``n`` and ``budget``."""
    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), n)
    out: dict[str, tuple[float, float]] = {}
    for label, name, select in STRATEGIES:
        rule = f"top:{max(1, round(n * n / 7))}" if select == "top" else select
        strategy = get_strategy(name)
        try:
            strategy.check_budget(n * n, budget)
        except Exception:  # the budget cannot be spent this way: no point
            out[label] = (float("nan"), float("nan"))
            continue
        per_map = [
            simulate(
                truth,
                strategy,
                grid,
                budget=budget,
                delta=DELTA,
                repeats=repeats,
                seed=seed,
                select=rule,
            ).f1
            for truth in maps.values()
        ]
        per_repeat = np.mean(per_map, axis=0)
        out[label] = (float(per_repeat.mean()), standard_error(per_repeat))
    return out


def main(argv: list[str] | None = None) -> int:
    """Run one experiment, print its table and write its plot; 0 on success."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", choices=("granularity", "budget"), required=True)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--budget", type=int, default=980)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--png", metavar="PATH")
    args = parser.parse_args(argv)
    maps = {name: make() for name, make in SYNTHETIC_MAPS.items()}
    maps["tabletop_truth"] = load_truth(HERE / "data" / "tabletop_truth.npy")
    wall, cpu = time.perf_counter(), time.process_time()
    if args.experiment == "granularity":
        xs = list(range(4, 11))
        points = [curve(maps, n, args.budget, args.repeats, args.seed) for n in xs]
        x_label = f"grid size N (Q = {args.budget})"
    else:
        xs = [round(args.budget * f) for f in (0.25, 0.5, 0.75, 1.0, 1.5, 2.0)]
        points = [curve(maps, 7, q, args.repeats, args.seed) for q in xs]
        x_label = "budget Q (7 x 7 grid)"
    print(
        f"{args.experiment}: mean F1 over {len(maps)} maps ({', '.join(maps)}), "
        f"{args.repeats} repeats each, seed {args.seed}, delta {DELTA}"
    )
    header = f"{'x':>6s} " + " ".join(f"{label:>20s}" for label, *_ in STRATEGIES)
    print(header)
    for x, point in zip(xs, points, strict=True):
        cells = [
            f"{point[label][0]:.3f}±{point[label][1]:.3f}"
            if np.isfinite(point[label][0])
            else "n/a"
            for label, *_ in STRATEGIES
        ]
        print(f"{x:>6d} " + " ".join(f"{c:>20s}" for c in cells))
    times = os.times()
    print(
        f"(wall {time.perf_counter() - wall:.1f} s, CPU {time.process_time() - cpu:.1f} s; "
        f"children CPU {times.children_user + times.children_system:.1f} s)"
    )
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for label, *_ in STRATEGIES:
            mean = np.array([p[label][0] for p in points])
            se = np.array([p[label][1] for p in points])
            ax.errorbar(xs, mean, yerr=se, marker="o", capsize=3, label=label)
        ax.set_xlabel(x_label)
        ax.set_ylabel("mean F1 over maps")
        ax.set_title(f"{args.experiment}: {len(maps)} maps, {args.repeats} repeats each")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.png, dpi=120)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
