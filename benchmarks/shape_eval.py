"""Blind spots of any shape and localisation over delta, side by side (test doubles).

Truth maps: the committed ones (``benchmarks/data/tabletop_truth.npy``, ``benchmarks/maps.py``,
``benchmarks/maps_unseen.py``) and the held-out ones (``benchmarks/maps_heldout.py``), searched
on a 7 x 7 grid with budget Q on common random numbers (``pytest_pbs.core.strategy_eval``).

``--part irregular``: the window scan (``significant``, W = 3, iterative) against the subset
scan (``subset``, :mod:`pytest_pbs.core.stats.subsets`) on the same uniform rollouts, both
permutation tests at alpha (R permutations): false alarms on flat fields, power (P(p <=
alpha)) and localisation F1 / IoU against ``{p >= mean(p) + delta}`` (delta 0.2 for the
committed maps of ``maps.py`` and the bundled policy's, 0.1 for the unseen and held-out ones).

``--part walther``: the window scan's power with its plain maximum against Walther's
size-dependent calibration (the largest ``sqrt(2 LLR) - sqrt(2 ln(e m / a))`` over windows of
``a`` of the ``m`` cells, calibrated by the same permutations), flat field first.

``--part delta``: F1 and IoU for delta in 0.1, 0.15, 0.2, 0.3 for every strategy and selection,
mean over the maps of each set, with standard errors over repeats (repeats are independent; a
set's SE comes from the per-repeat mean over its maps). ``margin`` is the delta-region rule
(:mod:`pytest_pbs.core.stats.margin`) on the uniform grid and on ``refine``'s leaves.

    python benchmarks/shape_eval.py --part irregular|delta|walther [--repeats 40] [--budget 980]
        [--permutations 199] [--seed 0] [--sets committed heldout graded] [--out FILE]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from maps import DELTA, SYNTHETIC_MAPS, oracle_f1
from maps_heldout import DELTAS, GRADED_MAPS, HELDOUT_MAPS, IRREGULAR_MAPS
from maps_unseen import DELTA as UNSEEN_DELTA
from maps_unseen import UNSEEN_MAPS

from pytest_pbs.core.leaves import coarse_totals
from pytest_pbs.core.search import get_strategy
from pytest_pbs.core.stats.margin import margin_selection
from pytest_pbs.core.stats.metrics import localisation
from pytest_pbs.core.stats.selection import scan_counts
from pytest_pbs.core.stats.subsets import subset_scan
from pytest_pbs.core.strategy_eval import (
    load_truth,
    reference_region,
    repeat_generators,
    simulate_refined_search,
    simulate_search,
)
from pytest_pbs.core.workspace import Grid, Workspace

HERE = Path(__file__).resolve().parent
GRID = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 7)


def map_sets() -> dict[str, dict[str, tuple[np.ndarray, float]]]:
    """``{set: {map: (truth, delta of the irregular part)}}``."""
    return {
        "committed": {
            "tabletop_truth": (load_truth(HERE / "data" / "tabletop_truth.npy"), DELTA),
            **{name: (make(), DELTA) for name, make in SYNTHETIC_MAPS.items()},
            **{name: (make(), UNSEEN_DELTA) for name, make in UNSEEN_MAPS.items()},
        },
        "heldout": {name: (make(), UNSEEN_DELTA) for name, make in HELDOUT_MAPS.items()},
        "graded": {name: (make(), UNSEEN_DELTA) for name, make in GRADED_MAPS.items()},
    }


def scans(counts: np.ndarray, failures: np.ndarray, args: argparse.Namespace, rng) -> tuple:
    """The window scan and the subset scan of one map, each on its own permutation stream."""
    window = scan_counts(
        counts, failures, max_window=3, permutations=args.permutations, alpha=args.alpha, rng=rng
    )
    subset = subset_scan(
        counts, failures, permutations=args.permutations, alpha=args.alpha, rng=rng
    )
    return window, subset


def irregular(args: argparse.Namespace) -> list[str]:
    """False alarms, power and F1 of the window scan and the subset scan."""
    uniform = get_strategy("uniform")
    lines = [
        f"window scan vs subset scan: 7x7, Q = {args.budget}, alpha {args.alpha}, "
        f"R = {args.permutations}, {args.repeats} repeats per map",
        "| map | set | power window (SE) | power subset (SE) | F1 window (SE) | "
        "F1 subset (SE) | IoU window | IoU subset |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for base in (0.15, 0.5):
        flat = np.full((14, 14), base)
        hits = np.zeros((2, args.flat_repeats))
        for r in range(args.flat_repeats):
            n, c = simulate_search(flat, uniform, GRID, args.budget, seed=args.seed + 7, repeat=r)
            w, s = scans(n, c, args, repeat_generators(args.seed + 7, r)[3])
            hits[:, r] = (w.p_value <= args.alpha, s.p_value <= args.alpha)
        se = np.sqrt(hits.mean(axis=1) * (1 - hits.mean(axis=1)) / args.flat_repeats)
        lines.append(
            f"| flat {base:g} (false alarms) | - | {hits[0].mean():.3f} ({se[0]:.3f}) | "
            f"{hits[1].mean():.3f} ({se[1]:.3f}) | | | | |"
        )
        print(lines[-1], flush=True)
    sets = map_sets()
    chosen = {**sets["committed"], **{k: sets["heldout"][k] for k in IRREGULAR_MAPS}}
    for name, (truth, delta) in chosen.items():
        reference = reference_region(truth, delta)
        rows = np.zeros((6, args.repeats))
        for r in range(args.repeats):
            n, c = simulate_search(truth, uniform, GRID, args.budget, seed=args.seed, repeat=r)
            w, s = scans(n, c, args, repeat_generators(args.seed, r)[3])
            lw, ls = localisation(w.selected, reference), localisation(s.selected, reference)
            rows[:, r] = (
                w.p_value <= args.alpha,
                s.p_value <= args.alpha,
                lw.f1,
                ls.f1,
                lw.iou,
                ls.iou,
            )
        m = rows.mean(axis=1)
        se = rows.std(axis=1, ddof=1) / math.sqrt(args.repeats)
        where = "held-out" if name in IRREGULAR_MAPS else "committed"
        lines.append(
            f"| {name} | {where} | {m[0]:.3f} ({se[0]:.3f}) | {m[1]:.3f} ({se[1]:.3f}) "
            f"| {m[2]:.3f} ({se[2]:.3f}) | {m[3]:.3f} ({se[3]:.3f}) | {m[4]:.3f} | "
            f"{m[5]:.3f} |"
        )
        print(lines[-1], flush=True)
    return lines


def penalised_maxima(counts: np.ndarray, failures: np.ndarray, max_window: int = 3) -> np.ndarray:
    """Walther's size-dependent calibration as one statistic: the largest
    ``sqrt(2 LLR_w) - sqrt(2 ln(e m / a_w))`` over the windows (``a_w`` cells of ``m``), for each
    map ``failures[r]`` (``(R, n, n)``)."""
    from pytest_pbs.core.stats.llr import scan_llr
    from pytest_pbs.core.stats.selection import block_sums, summed_area, window_shapes

    n = counts.shape[0]
    n_total = float(counts.sum())
    c_total = failures.reshape(failures.shape[0], -1).sum(axis=1).astype(np.float64)
    tn, tc = summed_area(counts), summed_area(failures)
    best = np.full(failures.shape[0], -np.inf)
    for h, w in window_shapes(n, max_window):
        llr = scan_llr(
            block_sums(tc, h, w),
            block_sums(tn, h, w)[None].astype(np.float64),
            c_total[:, None, None],
            n_total,
        )
        score = np.sqrt(2 * np.maximum(llr, 0)) - np.sqrt(2 * np.log(np.e * n * n / (h * w)))
        best = np.maximum(best, score.reshape(failures.shape[0], -1).max(axis=1))
    return best


def walther(args: argparse.Namespace) -> list[str]:
    """Power of the window scan with and without Walther's size-dependent calibration."""
    from pytest_pbs.core.stats.selection import permuted_cell_failures

    uniform = get_strategy("uniform")
    lines = [
        f"window scan, plain maximum vs Walther's size-dependent calibration: 7x7, Q = "
        f"{args.budget}, alpha {args.alpha}, R = {args.permutations}, {args.repeats} repeats",
        "| map | power plain (SE) | power Walther (SE) |",
        "|---|---|---|",
    ]
    sets = map_sets()
    chosen = {
        "flat 0.15": (np.full((14, 14), 0.15), 0.1),
        **sets["committed"],
        **{k: sets["heldout"][k] for k in IRREGULAR_MAPS},
    }
    for name, (truth, _) in chosen.items():
        hits = np.zeros((2, args.repeats))
        for r in range(args.repeats):
            n, c = simulate_search(truth, uniform, GRID, args.budget, seed=args.seed, repeat=r)
            rng = repeat_generators(args.seed, r)[3]
            drawn = permuted_cell_failures(n, int(c.sum()), args.permutations, rng)
            drawn = drawn.reshape(-1, *n.shape)
            window = scan_counts(
                n,
                c,
                max_window=3,
                permutations=args.permutations,
                alpha=args.alpha,
                rng=rng,
                max_steps=1,
            )
            observed = penalised_maxima(n, c[None])[0]
            larger = int((penalised_maxima(n, drawn) >= observed - 1e-9).sum())
            hits[:, r] = (
                window.p_value <= args.alpha,
                (1 + larger) / (args.permutations + 1) <= args.alpha,
            )
        m, se = hits.mean(axis=1), hits.std(axis=1, ddof=1) / math.sqrt(args.repeats)
        lines.append(f"| {name} | {m[0]:.3f} ({se[0]:.3f}) | {m[1]:.3f} ({se[1]:.3f}) |")
        print(lines[-1], flush=True)
    return lines


ROWS = (
    "uniform significant",
    "uniform top:7",
    "uniform mixture",
    "sequential mixture",
    "refine",
    "uniform subset",
    "uniform margin",
    "refine margin",
    "refine & margin",
)


def _spread_leaves(partition, fine_n: np.ndarray, fine_c: np.ndarray) -> tuple:
    """Each finest cell gets its leaf's rate and an equal share of the leaf's rollouts."""
    leaves, index = partition.finest_leaf_index()
    n_leaf = np.bincount(index.ravel(), weights=fine_n.ravel(), minlength=len(leaves))
    c_leaf = np.bincount(index.ravel(), weights=fine_c.ravel(), minlength=len(leaves))
    area = np.bincount(index.ravel(), minlength=len(leaves)).astype(np.float64)
    return (n_leaf / area)[index], (c_leaf / area)[index]


def one_repeat(truth: np.ndarray, r: int, args: argparse.Namespace) -> dict[str, list[tuple]]:
    """Selections of every row at every delta for one repeat: ``{row: [(f1, iou), ...]}``."""
    rng = repeat_generators(args.seed, r)[3]
    references = [reference_region(truth, d) for d in DELTAS]
    out: dict[str, list[tuple]] = {}

    def score(row: str, picks: list[np.ndarray]) -> None:
        out[row] = [(lo.f1, lo.iou) for lo in map(localisation, picks, references)]

    uniform = get_strategy("uniform")
    n, c = simulate_search(truth, uniform, GRID, args.budget, seed=args.seed, repeat=r)
    window, subset = scans(n, c, args, rng)
    score("uniform significant", [window.selected] * len(DELTAS))
    score("uniform top:7", [uniform.select(n, c, "top:7", rng)] * len(DELTAS))
    score(
        "uniform mixture",
        [uniform.select(n, c, "mixture", rng, permutations=args.permutations)] * len(DELTAS),
    )
    score("uniform subset", [subset.selected] * len(DELTAS))
    gate = window.p_value <= args.alpha
    score("uniform margin", [margin_selection(n, c, d, gate=gate) for d in DELTAS])
    sequential = get_strategy("sequential")
    n2, c2 = simulate_search(truth, sequential, GRID, args.budget, seed=args.seed, repeat=r)
    score(
        "sequential mixture",
        [sequential.select(n2, c2, "mixture", rng, permutations=args.permutations)] * len(DELTAS),
    )
    refine = get_strategy("refine")
    partition, fine_n, fine_c = simulate_refined_search(
        truth, refine, GRID, args.budget, seed=args.seed, repeat=r
    )
    chosen = refine.select_leaves(partition, fine_n, fine_c, rng, permutations=args.permutations)
    score("refine", [chosen.finest_selection()] * len(DELTAS))
    coarse_n, coarse_c = coarse_totals(fine_n, fine_c, partition.depth)
    coarse = scan_counts(
        coarse_n, coarse_c, permutations=args.permutations, alpha=args.alpha, rng=rng
    )
    spread_n, spread_c = _spread_leaves(partition, fine_n, fine_c)
    gate = coarse.p_value <= args.alpha
    margins = [margin_selection(spread_n, spread_c, d, gate=gate) for d in DELTAS]
    score("refine margin", margins)
    # refine's blind spot cut at the margin: the delta-region inside the region refine found
    score("refine & margin", [chosen.finest_selection() & m for m in margins])
    return out


def over_delta(args: argparse.Namespace) -> list[str]:
    """The F1 / IoU over delta table."""
    lines = [
        f"localisation over delta: 7x7, Q = {args.budget}, R = {args.permutations}, "
        f"{args.repeats} repeats per map; mean F1 (SE) / mean IoU over each set's maps",
        "| set | strategy / selection | " + " | ".join(f"delta {d:g}" for d in DELTAS) + " |",
        "|---|---|" + "---|" * len(DELTAS),
    ]
    sets = map_sets()
    for set_name in args.sets:
        maps = sets[set_name]
        f1 = np.zeros((len(ROWS), len(maps), len(DELTAS), args.repeats))
        iou = np.zeros_like(f1)
        for m, (truth, _) in enumerate(maps.values()):
            for r in range(args.repeats):
                result = one_repeat(truth, r, args)
                for i, row in enumerate(ROWS):
                    f1[i, m, :, r] = [v[0] for v in result[row]]
                    iou[i, m, :, r] = [v[1] for v in result[row]]
        oracle = [
            np.mean([oracle_f1(reference_region(t, d))[0] for t, _ in maps.values()])
            for d in DELTAS
        ]
        lines.append(
            f"| {set_name} ({len(maps)} maps) | best 7x7 selection (oracle) | "
            + " | ".join(f"{v:.3f}" for v in oracle)
            + " |"
        )
        per_repeat = f1.mean(axis=1)  # (rows, deltas, repeats)
        for i, row in enumerate(ROWS):
            cells = []
            for d in range(len(DELTAS)):
                values = per_repeat[i, d]
                se = values.std(ddof=1) / math.sqrt(args.repeats)
                cells.append(f"{values.mean():.3f} ({se:.3f}) / {iou[i, :, d].mean():.3f}")
            lines.append(f"| {set_name} ({len(maps)} maps) | {row} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    return lines


def main() -> None:
    """Run one part and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("irregular", "delta", "walther"), required=True)
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--flat-repeats", type=int, default=200)
    parser.add_argument("--budget", type=int, default=980)
    parser.add_argument("--permutations", type=int, default=199)
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sets", nargs="+", default=["committed", "heldout", "graded"])
    parser.add_argument("--out")
    args = parser.parse_args()
    wall, cpu = time.perf_counter(), time.process_time()
    parts = {"irregular": irregular, "delta": over_delta, "walther": walther}
    lines = parts[args.part](args)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    lines.append(
        f"wall {wall:.0f} s, CPU {cpu:.0f} s, load {tuple(round(v, 1) for v in os.getloadavg())}"
    )
    print(lines[-1])
    if args.out:
        with open(args.out, "a", encoding="utf-8") as handle:
            handle.write("\n".join(lines) + "\n\n")


if __name__ == "__main__":
    main()
