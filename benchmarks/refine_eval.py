"""Refinement below the grid: F1 targets at one budget, paired against uniform + top-7.

Three sets of truth maps, each searched ``--repeats`` times per strategy on common random
numbers (``pytest_pbs.core.strategy_eval``: the k-th rollout of a cell in repeat r is the same
for every strategy that samples that cell k times), so differences are paired per repeat:

- the bundled policy's committed 14 x 14 ground truth (``benchmarks/data/tabletop_truth.npy``,
  reference ``{p >= mean + 0.2}``), target F1 >= 0.90;
- the search comparison's synthetic maps (``benchmarks/maps.py``, delta 0.2), target mean
  F1 >= 0.85;
- unseen shapes (``benchmarks/maps_unseen.py``: ring, L-shape, two small blobs, small corner
  blob; delta 0.1), target mean F1 >= 0.80.

A set's mean F1 is the mean over its maps; its standard error comes from the per-repeat mean
over the maps (repeats are independent), and so does the paired difference's.

Usage::

    PYTHONPATH=. python benchmarks/refine_eval.py [--repeats 100] [--budget 980] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from maps import DELTA, SYNTHETIC_MAPS
from maps_unseen import DELTA as UNSEEN_DELTA
from maps_unseen import UNSEEN_MAPS

from pytest_pbs.core.search import get_strategy
from pytest_pbs.core.strategy_eval import load_truth, simulate, standard_error
from pytest_pbs.core.workspace import Grid, Workspace

HERE = Path(__file__).resolve().parent
#: (label, strategy, selection): the rows; the first is the pairing baseline.
ROWS: tuple[tuple[str, str, str | None], ...] = (
    ("uniform top:7", "uniform", "top:7"),
    ("sequential mixture", "sequential", "mixture"),
    ("refine", "refine", None),
)
#: Targets on each set's mean F1 for ``refine``.
TARGETS = {"tabletop": 0.90, "synthetic": 0.85, "unseen": 0.80}


def map_sets() -> dict[str, dict[str, tuple[np.ndarray, float]]]:
    """``{set: {map: (truth, delta)}}``."""
    return {
        "tabletop": {"tabletop_truth": (load_truth(HERE / "data" / "tabletop_truth.npy"), DELTA)},
        "synthetic": {name: (make(), DELTA) for name, make in SYNTHETIC_MAPS.items()},
        "unseen": {name: (make(), UNSEEN_DELTA) for name, make in UNSEEN_MAPS.items()},
    }


def main(argv: list[str] | None = None) -> int:
    """Run every set and strategy, print the tables; 0 on success."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--budget", type=int, default=980)
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="OUT", help="also write the per-repeat F1 as JSON")
    args = parser.parse_args(argv)
    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), args.grid)
    wall, cpu = time.perf_counter(), time.process_time()
    print(
        f"refine evaluation: {args.grid}x{args.grid} grid, Q = {args.budget}, {args.repeats} "
        f"repeats, seed {args.seed}, common random numbers; synthetic and unseen maps are test "
        "doubles"
    )
    out: dict[str, object] = {}
    for set_name, maps in map_sets().items():
        print(f"\n[{set_name}]")
        print(f"{'map':18s} " + " ".join(f"{label:>20s}" for label, *_ in ROWS))
        f1: dict[str, list[np.ndarray]] = {label: [] for label, *_ in ROWS}
        for name, (truth, delta) in maps.items():
            cells = []
            for label, strategy, select in ROWS:
                result = simulate(
                    truth,
                    get_strategy(strategy),
                    grid,
                    budget=args.budget,
                    delta=delta,
                    repeats=args.repeats,
                    seed=args.seed,
                    select=select,
                )
                f1[label].append(result.f1)
                cells.append(f"{result.f1.mean():.3f}±{standard_error(result.f1):.3f}")
            print(f"{name:18s} " + " ".join(f"{c:>20s}" for c in cells))
        base = np.mean(f1[ROWS[0][0]], axis=0)
        print(f"{'mean over maps':18s} ", end="")
        summary = {}
        for label, *_ in ROWS:
            per_repeat = np.mean(f1[label], axis=0)
            diff = per_repeat - base
            summary[label] = {
                "mean_f1": float(per_repeat.mean()),
                "se": standard_error(per_repeat),
                "paired_vs_uniform_top7": float(diff.mean()),
                "paired_se": standard_error(diff),
                "per_map": [float(v.mean()) for v in f1[label]],
            }
            print(f"{per_repeat.mean():>14.3f}±{standard_error(per_repeat):.3f}", end=" ")
        print()
        print(f"{'paired vs uniform':18s} ", end="")
        for label, *_ in ROWS:
            s = summary[label]
            print(f"{s['paired_vs_uniform_top7']:>+14.3f}±{s['paired_se']:.3f}", end=" ")
        print()
        got = summary["refine"]["mean_f1"]
        verdict = "met" if got >= TARGETS[set_name] else "MISSED"
        print(f"target refine mean F1 >= {TARGETS[set_name]:.2f}: {got:.3f} -> {verdict}")
        out[set_name] = summary
    times = os.times()
    print(
        f"\n(wall {time.perf_counter() - wall:.1f} s, CPU {time.process_time() - cpu:.1f} s; "
        f"children CPU {times.children_user + times.children_system:.1f} s)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
