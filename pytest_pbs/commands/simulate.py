"""``pytest-pbs simulate``: a search strategy evaluated on a known truth map (docs/method.md §6)."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pytest_pbs.commands import refuse_output_onto_input, write_json_option
from pytest_pbs.core.documents import MapFieldsJson, RegionJson
from pytest_pbs.core.leaves import coarse_totals, leaves_report
from pytest_pbs.core.search import STRATEGIES, get_strategy
from pytest_pbs.core.search.base import MIXTURE_SELECTION, BoolGrid, IntGrid, SearchStrategy
from pytest_pbs.core.search.refine import RefineStrategy
from pytest_pbs.core.stats.intervals import wilson_interval
from pytest_pbs.core.stats.llr import cell_llr, set_llr
from pytest_pbs.core.stats.moran import morans_i
from pytest_pbs.core.stats.regions import connected_regions
from pytest_pbs.core.stats.selection import (
    ScanResult,
    SelectionRule,
    check_permutations,
    scan_counts,
)
from pytest_pbs.core.strategy_eval import (
    FloatArray,
    ScanOptions,
    SimulationResult,
    load_truth,
    paired_difference,
    repeat_generators,
    simulate,
    simulate_refined_search,
    simulate_search,
)
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import parse_option

HELP = "evaluate a search strategy on a truth map of failure probabilities (Monte Carlo)"

_EPILOG = f"""\
TRUTH.npy is an H x W array of true failure probabilities over the workspace, row 0 = the
smallest y. Each repeat runs the strategy with the budget, draws every rollout's outcome as
Bernoulli(truth) at its position (truth cell by the floor/clip convention), selects cells and
scores them against the reference region {{p >= mean(p) + delta}} on the H x W grid. The JSON
holds mean, std and standard error (over repeats) of precision, recall, f1 and iou, per-repeat
values, and the report fields of docs/method.md §6 (grid, workspace, cells, regions, scan_p,
...) for repeat 0 of the first strategy. The window scan of significant and mixture uses
--max-window, --permutations and --alpha.

Several strategies (--strategy uniform,random) run on common random numbers: the k-th rollout
of a cell has the same position and outcome noise whichever strategy asks for it, so their
per-repeat metrics are paired; the summary gives each difference to the first strategy with
the standard error of the paired differences.

Strategies: {", ".join(STRATEGIES)}. Selections: top:M, kneedle, significant, {MIXTURE_SELECTION}
(default: the strategy's own, top:7 for the paper's three, mixture for sequential).
Negative bounds: use the --workspace=XMIN,XMAX,YMIN,YMAX form.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.epilog = _EPILOG
    parser.add_argument("--truth", metavar="TRUTH.npy", required=True, help="truth map (.npy)")
    parser.add_argument(
        "--workspace",
        metavar="XMIN,XMAX,YMIN,YMAX",
        default="0,1,0,1",
        help="workspace the truth map covers (default 0,1,0,1; use the = form for negatives)",
    )
    parser.add_argument("--grid", metavar="N", default="7", help="search grid size (default 7)")
    parser.add_argument("--budget", metavar="Q", default="980", help="rollouts (default 980)")
    parser.add_argument(
        "--strategy",
        metavar="NAME[,NAME...]",
        default="uniform",
        help="search strategy, or several separated by commas (default uniform)",
    )
    parser.add_argument("--select", metavar="RULE", default=None, help="selection rule")
    parser.add_argument(
        "--max-window", metavar="W", default="3", help="scan window side (default 3)"
    )
    parser.add_argument(
        "--permutations", metavar="R", default="999", help="scan permutations (default 999)"
    )
    parser.add_argument("--alpha", metavar="A", default="0.05", help="scan level (default 0.05)")
    parser.add_argument(
        "--delta", metavar="D", default="0.2", help="reference offset above mean(p) (default 0.2)"
    )
    parser.add_argument("--repeats", metavar="R", default="100", help="repeats (default 100)")
    parser.add_argument("--seed", metavar="S", default="0", help="seed (default 0)")
    parser.add_argument("--json", metavar="OUT", help="write the results JSON here")
    parser.add_argument("--quiet", action="store_true", help="do not print the summary")


def _positive_int(raw: str, name: str, where: str) -> int:
    try:
        value = int(str(raw).strip())
    except ValueError:
        raise PbsInputError(
            f"invalid {name} {raw!r} from {where}: must be an integer >= 1"
        ) from None
    if value < 1:
        raise PbsInputError(f"invalid {name} {raw!r} from {where}: must be an integer >= 1")
    return value


def _parse_select(value: str | None) -> SelectionRule | str | None:
    if value is None:
        return None
    if value.strip().lower() == MIXTURE_SELECTION:
        return MIXTURE_SELECTION
    return SelectionRule.parse(value, "--select")


@dataclass(frozen=True)
class _Inputs:
    """The command's validated arguments."""

    truth: FloatArray
    grid: Grid
    budget: int
    repeats: int
    seed: int
    delta: float
    strategies: tuple[SearchStrategy, ...]
    select: SelectionRule | str | None
    scan: ScanOptions


def _parse_inputs(args: argparse.Namespace) -> _Inputs:
    """Validate every argument (in the order of the options' help) and read the truth map."""
    grid_n = parse_option("grid", args.grid, "--grid")
    workspace = Workspace.from_sequence(args.workspace, where="--workspace")
    budget = _positive_int(args.budget, "budget", "--budget")
    repeats = _positive_int(args.repeats, "repeats", "--repeats")
    seed = parse_option("seed", args.seed, "--seed")
    max_window = int(parse_option("max_window", args.max_window, "--max-window"))
    permutations = int(parse_option("permutations", args.permutations, "--permutations"))
    alpha = float(parse_option("alpha", args.alpha, "--alpha"))
    refused = check_permutations(permutations, alpha)
    if refused is not None:
        raise PbsInputError(f"--permutations: {refused}")
    try:
        delta = float(args.delta)
    except ValueError:
        raise PbsInputError(f"invalid delta {args.delta!r} from --delta: not a number") from None
    if not np.isfinite(delta):
        raise PbsInputError(f"invalid delta {args.delta!r} from --delta: must be finite")
    names = [name.strip() for name in str(args.strategy).split(",")]
    strategies = tuple(get_strategy(name, "--strategy") for name in names)
    select = _parse_select(args.select)
    return _Inputs(
        truth=load_truth(args.truth),
        grid=Grid(workspace, int(grid_n)),
        budget=int(budget),
        repeats=int(repeats),
        seed=int(seed),
        delta=delta,
        strategies=strategies,
        select=select,
        scan={"max_window": max_window, "permutations": permutations, "alpha": alpha},
    )


def run(args: argparse.Namespace) -> int:
    """Run the simulation; 0 on success."""
    refuse_output_onto_input([("--truth", args.truth)], [("--json", args.json)])
    inputs = _parse_inputs(args)
    results = [
        simulate(
            inputs.truth,
            strategy,
            inputs.grid,
            budget=inputs.budget,
            delta=inputs.delta,
            repeats=inputs.repeats,
            seed=inputs.seed,
            select=inputs.select,
            **inputs.scan,
        )
        for strategy in inputs.strategies
    ]
    report = _simulation_report(str(args.truth), inputs, results)
    if args.json:
        write_json_option("--json", args.json, report, "the results")
    if not args.quiet:
        _print_summary(results, args.truth, args.json)
    return 0


def _simulation_report(
    truth: str, inputs: _Inputs, results: list[SimulationResult]
) -> dict[str, object]:
    """The results JSON: the report fields of repeat 0 of the first strategy, then the
    metrics of every strategy and their paired differences to the first."""
    result = results[0]
    report: dict[str, object] = {
        **_first_search_fields(inputs, result.selection),
        "simulate": {
            "truth": truth,
            "truth_shape": list(inputs.truth.shape),
            "seed": inputs.seed,
            "report_fields_from_repeat": 0,
            "common_random_numbers": True,
            **result.to_json(),
        },
        **result.summary(),
    }
    if len(results) > 1:
        report["strategies"] = [r.to_json() for r in results]
        report["paired_differences"] = {
            other.strategy: {
                name: paired_difference(values, result.metrics()[name])
                for name, values in other.metrics().items()
            }
            for other in results[1:]
        }
    return report


def _first_search_fields(inputs: _Inputs, selection: str) -> dict[str, object]:
    """The docs/method.md §6 report fields (and a refining search's leaves) of repeat 0 of the
    first strategy."""
    first, grid, seed, select = inputs.strategies[0], inputs.grid, inputs.seed, inputs.select
    leaf_fields: Mapping[str, object] = {}
    if isinstance(first, RefineStrategy):
        partition, fine_n, fine_c = simulate_refined_search(
            inputs.truth, first, grid, inputs.budget, seed=seed, repeat=0
        )
        counts, failures = coarse_totals(fine_n, fine_c, first.depth)
        if select in (None, MIXTURE_SELECTION):
            rng = repeat_generators(seed, 0)[3]
            chosen = first.select_leaves(partition, fine_n, fine_c, rng, **inputs.scan)
            leaf_fields = leaves_report(chosen, grid)
    else:
        counts, failures = simulate_search(
            inputs.truth, first, grid, inputs.budget, seed=seed, repeat=0
        )
    selected = first.select(counts, failures, select, repeat_generators(seed, 0)[3], **inputs.scan)
    scan = (
        scan_counts(counts, failures, **inputs.scan, rng=repeat_generators(seed, 0)[3])
        if inputs.scan["permutations"] > 0
        else None
    )
    return {**_run_report(grid, counts, failures, selected, selection, scan), **leaf_fields}


def _print_summary(results: list[SimulationResult], truth: str, json_path: str | None) -> None:
    result = results[0]
    for one in results:
        print(_format(one, truth))
    for other in results[1:]:
        diff = paired_difference(other.f1, result.f1)
        print(
            f"  f1 {other.strategy} - {result.strategy}: {diff['mean']:+.3f} ± "
            f"{diff['se']:.3f} (SE of the paired differences, common random numbers)"
        )
    if json_path:
        print(f"  results written to {json_path}")


def _format(result: SimulationResult, truth: str) -> str:
    summary = result.summary()
    lines = [
        f"simulate {result.strategy} ({result.selection}) on {truth}: Q = {result.budget}, "
        f"{result.grid}x{result.grid} grid, {result.repeats} repeats, reference "
        f"{result.reference_cells} cells",
    ]
    for name in ("precision", "recall", "f1", "iou"):
        lines.append(
            f"  {name:9s} {summary[name]['mean']:.3f} ± {summary[name]['std']:.3f} (SE of the "
            f"mean {summary[name]['se']:.3f})"
        )
    return "\n".join(lines)


def _run_report(
    grid: Grid,
    counts: IntGrid,
    failures: IntGrid,
    selected: BoolGrid,
    selection: str,
    scan: ScanResult | None,
) -> MapFieldsJson:
    """The docs/method.md §6 report fields of one simulated search (``scan``: its window scan
    with the command's W / R / alpha, when permutations run)."""
    llr = cell_llr(failures, counts)
    total_n, total_c = int(counts.sum()), int(failures.sum())
    regions, region_of = _regions(grid, counts, failures, selected)
    moran = morans_i(llr, counts > 0)
    return {
        "grid": grid.n,
        "workspace": list(grid.workspace.as_tuple()),
        "n_rollouts": total_n,
        "failures": total_c,
        "n_errors": 0,
        "fr": total_c / total_n if total_n else None,
        "morans_i": None if moran is None or not np.isfinite(moran) else float(moran),
        "region_llr": set_llr(selected, failures, counts),
        "scan_p": None if scan is None else scan.p_value,
        "max_window": None if scan is None else scan.max_window,
        "selection": selection,
        "cells": [
            {
                "row": r,
                "col": c,
                "bounds": list(grid.cell_bounds(r, c)),
                "n": int(counts[r, c]),
                "failures": int(failures[r, c]),
                "n_errors": 0,
                "fr": float(failures[r, c] / counts[r, c]) if counts[r, c] else None,
                "wilson": _listed(wilson_interval(int(failures[r, c]), int(counts[r, c]))),
                "llr": float(llr[r, c]),
                "selected": bool(selected[r, c]),
                "region": region_of.get((r, c)),
                "feasible": True,
            }
            for r, c in grid.cells()
        ],
        "regions": regions,
    }


def _regions(
    grid: Grid, counts: IntGrid, failures: IntGrid, selected: BoolGrid
) -> tuple[list[RegionJson], dict[tuple[int, int], int]]:
    """The report's regions (connected selected cells, largest LLR first, ids from 1) and the
    region id of each of their cells."""
    total_n, total_c = int(counts.sum()), int(failures.sum())
    regions: list[RegionJson] = []
    region_of: dict[tuple[int, int], int] = {}
    components = []
    for cells in connected_regions(selected):
        mask = np.zeros(counts.shape, dtype=bool)
        for cell in cells:
            mask[cell] = True
        components.append((set_llr(mask, failures, counts), cells, mask))
    components.sort(key=lambda item: (-item[0], item[1][0]))
    for index, (value, cells, mask) in enumerate(components, start=1):
        n_in, c_in = int(counts[mask].sum()), int(failures[mask].sum())
        bounds = [grid.cell_bounds(r, c) for r, c in cells]
        regions.append(
            {
                "id": index,
                "cells": [[r, c] for r, c in cells],
                "bounds": [
                    min(b[0] for b in bounds),
                    max(b[1] for b in bounds),
                    min(b[2] for b in bounds),
                    max(b[3] for b in bounds),
                ],
                "llr": value,
                "p_in": c_in / n_in if n_in else 0.0,
                "p_out": (total_c - c_in) / (total_n - n_in) if total_n > n_in else 0.0,
                "n_in": n_in,
                "failures_in": c_in,
            }
        )
        region_of.update({cell: index for cell in cells})
    return regions, region_of


def _listed(interval: tuple[float, float] | None) -> list[float] | None:
    return None if interval is None else list(interval)
