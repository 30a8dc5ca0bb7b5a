"""Search strategies compared side by side on truth maps (docs/method.md §4).

Runs every strategy on every map in one process at the same budget (default Q = 980 on the
7 x 7 grid, 100 repeats) and prints precision, recall, F1 and IoU as mean +- std, plus the
``sequential`` strategy at half the budget. The default maps are the synthetic test doubles of
:mod:`maps` (not policy outcomes); ``--truth PATH`` adds a real exhaustive ground-truth map
(an ``H x W`` ``.npy`` of failure probabilities, row 0 = smallest y), with ``--truth-delta``.
``--feasible REPORT.json`` restricts the search to the cells a real run of the scene could place
the distractor in (those with rollouts in that report: LIBERO's 26 of 49), as the plugin does.

Usage::

    .venv/bin/python benchmarks/search_eval.py [--repeats 100] [--budget 980] [--grid 7]
        [--truth PATH [--truth-delta D]] [--feasible REPORT.json] [--seed 0] [--json OUT]
    # LIBERO: its 14 x 14 truth, the 7 x 7 K = 20 map's feasible cells, Q = 20 x 26
    .venv/bin/python benchmarks/search_eval.py --truth benchmarks/data/libero_far_truth.npy \
        --feasible docs/libero-demo/blind-spot/<stem>.report.json --budget 520 --only-truth
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from maps import DELTA, SYNTHETIC_MAPS, oracle_f1

from pytest_pbs.core.search import get_strategy
from pytest_pbs.core.strategy_eval import load_truth, reference_region, simulate
from pytest_pbs.core.workspace import Grid, Workspace

#: (label, strategy, selection, budget factor): the rows of the table.
ROWS: tuple[tuple[str, str, str | None, float], ...] = (
    ("uniform top:7", "uniform", "top:7", 1.0),
    ("random top:7", "random", "top:7", 1.0),
    ("adaptive top:7", "adaptive", "top:7", 1.0),
    ("uniform mixture", "uniform", "mixture", 1.0),
    ("sequential top:7", "sequential", "top:7", 1.0),
    ("sequential mixture", "sequential", "mixture", 1.0),
    ("sequential mixture Q/2", "sequential", "mixture", 0.5),
    ("uniform mixture Q/2", "uniform", "mixture", 0.5),
    ("uniform top:7 Q/2", "uniform", "top:7", 0.5),
)


def feasible_cells(report_path: Path, grid: int) -> np.ndarray:
    """The ``grid x grid`` cells with rollouts in a report JSON (a real run's feasible cells)."""
    report = json.loads(report_path.read_text(encoding="utf-8"))
    if report.get("grid") != grid:
        raise SystemExit(f"{report_path}: its grid is {report.get('grid')}, not --grid {grid}")
    mask = np.zeros((grid, grid), dtype=bool)
    for cell in report["cells"]:
        mask[cell["row"], cell["col"]] = cell["n"] > 0
    return mask


def main(argv: list[str] | None = None) -> int:
    """Run the comparison and print the table; 0 on success."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--budget", type=int, default=980)
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--truth",
        action="append",
        default=[],
        metavar="PATH",
        help="add a real truth map .npy (repeatable)",
    )
    parser.add_argument(
        "--truth-delta",
        type=float,
        default=DELTA,
        metavar="D",
        help=f"delta of the reference region of --truth maps (default {DELTA})",
    )
    parser.add_argument(
        "--feasible",
        type=Path,
        metavar="REPORT.json",
        help="search only the cells with rollouts in this report (its grid must be --grid)",
    )
    parser.add_argument(
        "--only-truth", action="store_true", help="leave the synthetic maps out (needs --truth)"
    )
    parser.add_argument("--json", metavar="OUT", help="also write all results as JSON")
    args = parser.parse_args(argv)
    feasible = None if args.feasible is None else feasible_cells(args.feasible, args.grid)

    maps = {} if args.only_truth else {name: make() for name, make in SYNTHETIC_MAPS.items()}
    deltas = dict.fromkeys(maps, DELTA)
    for path in args.truth:
        name = Path(path).stem
        maps[name] = load_truth(path)
        deltas[name] = args.truth_delta

    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), args.grid)
    results: dict[str, dict[str, dict[str, object]]] = {}
    started = time.perf_counter()
    header = (
        f"{'map':12s} {'strategy':22s} {'Q':>5s} {'precision':>13s} {'recall':>13s} "
        f"{'F1':>13s} {'IoU':>13s} {'cells':>5s}"
    )
    print(
        f"search comparison: {args.grid}x{args.grid} grid, {args.repeats} repeats, seed "
        f"{args.seed}; synthetic maps are test doubles (benchmarks/maps.py)"
        + ("" if feasible is None else f"; {int(feasible.sum())} feasible cells ({args.feasible})")
    )
    print(header)
    print("-" * len(header))
    f1_by_row: dict[str, list[float]] = {label: [] for label, *_ in ROWS}
    for name, truth in maps.items():
        ref = reference_region(truth, deltas[name])
        best, best_m = oracle_f1(ref, args.grid)
        results[name] = {}
        for label, strategy_name, select, factor in ROWS:
            budget = round(args.budget * factor)
            result = simulate(
                truth,
                get_strategy(strategy_name),
                grid,
                budget=budget,
                delta=deltas[name],
                repeats=args.repeats,
                seed=args.seed,
                select=select,
                feasible=feasible,
            )
            summary = result.summary()
            f1_by_row[label].append(summary["f1"]["mean"])
            results[name][label] = result.to_json()
            cells = " ".join(
                f"{summary[m]['mean']:.3f}±{summary[m]['std']:.3f}"
                for m in ("precision", "recall", "f1", "iou")
            )
            print(
                f"{name:12s} {label:22s} {budget:5d} {cells} "
                f"{float(result.selected_cells.mean()):5.1f}"
            )
        print(
            f"{name:12s} {'(oracle 7x7 selection)':22s} {'':5s} {'':41s} "
            f"{best:.3f}        {'':6s} {best_m:5d}"
        )
    print("-" * len(header))
    print("mean F1 over maps:")
    for label, *_ in ROWS:
        print(f"  {label:22s} {np.mean(f1_by_row[label]):.3f}")
    print(f"({time.perf_counter() - started:.1f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
