"""Early acceptance over the grid of cases: P(passed early) per blind spot, flat-field budget.

Test double: synthetic Bernoulli fields on an N x N grid at base rate ``p``, with (or without)
one square blind spot ``s x s`` at rate ``min(1, p + delta)``, placed uniformly at random, run
stage by stage as ``--pbs-early-stop`` runs them (every cell gets rollouts ``k_{j-1}..k_j - 1``
at stage ``j``). For every run and every look but the last, the acceptance statistic is
computed (batched over runs) and the first look below ``ln beta`` is where the run would pass.
The rejection boundary is left out: a run that fails early cannot pass early, so
"accepted before the last look" bounds P(passed early) from above, and the flat-field budget
share from above too (``benchmarks/early_stop.py`` runs the whole procedure, rejection
included). Printed per case: that share with its Monte Carlo SE, for the acceptance as
implemented (``conditional``) and the plug-in design before (``mixture``, 2x2 +0.3); for a
flat field, the mean share of the budget a run uses, with its SE.

    python benchmarks/early_stop_grid.py [--runs 800] [--grids 3 7 14] [--ks 10 20]
        [--bases 0.02 0.15 0.5 0.65] [--stages 10] [--beta 0.04] [--cell-rise 0.5]
        [--rise 0.3] [--max-window 3] [--out FILE]

With ``--oracle`` it also prints, for a single-cell +cell-rise spot, the most any test could
pass a flat field by each look with the spot passed at most beta (Neyman-Pearson at a known
base rate): a lower bound of the flat budget of any acceptance that covers single cells.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from pytest_pbs.core.stats.acceptance import (
    acceptance_llr,
    design_shapes,
    interval_level,
    ville_beta,
)
from pytest_pbs.core.stats.sequential import mixture_llr, stage_bounds

SPOTS = ((1, "cell_rise"), (2, "rise"), (3, "rise"))


def synthetic_histories(
    n: int,
    k: int,
    stages: int,
    base: float,
    side: int,
    delta: float,
    runs: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Test double: ``(J, n, n)`` stage counts and ``(runs, J, n, n)`` stage failures."""
    bounds = stage_bounds(k, stages)
    counts = np.stack([np.full((n, n), b - a, dtype=np.int64) for a, b in bounds])
    rates = np.full((runs, n, n), base)
    if side:
        rows = rng.integers(0, n - side + 1, runs)
        cols = rng.integers(0, n - side + 1, runs)
        for dr in range(side):
            for dc in range(side):
                rates[np.arange(runs), rows + dr, cols + dc] = min(1.0, base + delta)
    failures = rng.binomial(counts[None], rates[:, None])
    return counts, failures.astype(np.int64)


def first_pass(statistics: np.ndarray, beta: float) -> np.ndarray:
    """Index of the first look below ``ln beta`` per run (``looks`` when none)."""
    below = statistics < math.log(beta)
    return np.where(below.any(axis=1), below.argmax(axis=1), statistics.shape[1])


def run_case(
    n: int, k: int, base: float, side: int, delta: float, args: argparse.Namespace
) -> dict[str, float]:
    """P(accepted early) (or budget share, flat) for both acceptances on one case."""
    rng = np.random.default_rng([args.seed, n, k, round(base * 1000), side])
    counts, failures = synthetic_histories(n, k, args.stages, base, side, delta, args.runs, rng)
    looks = counts.shape[0]
    shapes = design_shapes(n, args.max_window, args.rise, args.cell_rise)
    level = interval_level(args.beta, looks)
    new = np.stack(
        [
            acceptance_llr(counts[: j + 1], failures[:, : j + 1], shapes, level)
            for j in range(looks - 1)
        ],
        axis=1,
    )
    old_side = min(2, args.max_window, n)
    old = np.stack(
        [
            mixture_llr(
                failures[:, : j + 1].sum(axis=1), counts[: j + 1].sum(axis=0), 0.3, old_side
            )
            for j in range(looks - 1)
        ],
        axis=1,
    )
    ends = np.array([b for _, b in stage_bounds(k, args.stages)], dtype=np.float64) / k
    out: dict[str, float] = {}
    for name, stats, beta in (("new", new, ville_beta(args.beta)), ("old", old, args.beta)):
        stop = first_pass(stats, beta)
        early = stop < looks - 1
        out[f"{name}_early"] = float(early.mean())
        share = ends[np.minimum(stop, looks - 1)]
        out[f"{name}_share"] = float(share.mean())
        out[f"{name}_share_se"] = float(share.std(ddof=1) / math.sqrt(args.runs))
    return out


def oracle_flat_acceptance(
    n: int, k: int, stages: int, base: float, delta: float, beta: float, runs: int, seed: int
) -> list[float]:
    """Per look: the largest P(flat field passed by it) of any test passing a uniformly placed
    single-cell ``+delta`` spot at most ``beta`` then (Neyman-Pearson, base rate known)."""
    rng = np.random.default_rng([seed, 0x0AC1E])
    q = min(1.0 - 1e-12, base + delta)
    out = []
    for _, end in stage_bounds(k, stages)[:-1]:
        flat = rng.binomial(end, base, (runs, n * n))
        spot = flat.copy()
        spot[np.arange(runs), rng.integers(0, n * n, runs)] = rng.binomial(end, q, runs)

        def mixture(c: np.ndarray, end: int = end) -> np.ndarray:
            terms = c * math.log(q / base) + (end - c) * math.log((1 - q) / (1 - base))
            top = terms.max(axis=1, keepdims=True)
            return top[:, 0] + np.log(np.exp(terms - top).mean(axis=1))

        cut = np.quantile(mixture(spot), beta)
        out.append(float((mixture(flat) < cut).mean()))
    return out


def case_row(n: int, k: int, base: float, side: int, delta: float, args) -> tuple[str, float]:
    """One table row and the case's P(passed early) (0 for a flat field)."""
    r = run_case(n, k, base, side, delta, args)
    if side == 0:
        return (
            f"| {n} | {k} | {base:g} | flat | - | - | {r['new_share']:.3f} "
            f"({r['new_share_se']:.3f}) | {r['old_share']:.3f} ({r['old_share_se']:.3f}) |"
        ), 0.0
    errors = [
        math.sqrt(max(v, 1e-9) * (1 - v) / args.runs) for v in (r["new_early"], r["old_early"])
    ]
    return (
        f"| {n} | {k} | {base:g} | {side}x{side} +{delta:g} | {r['new_early']:.3f} "
        f"({errors[0]:.3f}) | {r['old_early']:.3f} ({errors[1]:.3f}) | | |"
    ), r["new_early"]


def oracle_lines(args: argparse.Namespace) -> list[str]:
    """The Neyman-Pearson bound on the flat budget, per K."""
    lines = []
    for k in args.ks:
        bound = oracle_flat_acceptance(
            7, k, args.stages, 0.15, args.cell_rise, args.beta, 20000, args.seed
        )
        ends = [b / k for _, b in stage_bounds(k, args.stages)]
        share = ends[0] + sum((1 - a) * (ends[i + 1] - ends[i]) for i, a in enumerate(bound))
        lines.append(
            f"oracle (7x7, K {k}, base 0.15, 1x1 +{args.cell_rise:g}): most a flat field can "
            f"pass by each look {[round(a, 3) for a in bound]}; "
            f"flat budget share >= {share:.3f}"
        )
    return lines


def main() -> None:
    """Print the table over the grid of cases."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=800)
    parser.add_argument("--grids", type=int, nargs="+", default=[3, 7, 14])
    parser.add_argument("--ks", type=int, nargs="+", default=[10, 20])
    parser.add_argument("--bases", type=float, nargs="+", default=[0.02, 0.15, 0.5, 0.65])
    parser.add_argument("--stages", type=int, default=10)
    parser.add_argument("--beta", type=float, default=0.04)
    parser.add_argument("--rise", type=float, default=0.3)
    parser.add_argument("--cell-rise", type=float, default=0.5)
    parser.add_argument("--max-window", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--oracle", action="store_true")
    parser.add_argument("--out")
    args = parser.parse_args()
    wall, cpu = time.perf_counter(), time.process_time()
    se = math.sqrt(args.beta * (1 - args.beta) / args.runs)
    lines = [
        f"early acceptance, {args.stages} stages, beta {args.beta:g}, family: squares 1x1 "
        f"+{args.cell_rise:g} (0: none), 2x2 .. {args.max_window}x{args.max_window} "
        f"+{args.rise:g} (sides < N); {args.runs} runs per case; SE at beta {se:.4f}",
        "| N | K | base | spot | P(passed early) conditional (SE) | before: mixture (SE) | "
        "flat budget share conditional (SE) | before (SE) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(lines), flush=True)
    worst = 0.0
    for n in args.grids:
        for k in args.ks:
            for base in args.bases:
                spots = [(side, getattr(args, attr)) for side, attr in SPOTS if side < n]
                for side, delta in [(0, 0.0), *spots]:
                    row, early = case_row(n, k, base, side, delta, args)
                    worst = max(worst, early)
                    lines.append(row)
                    print(row, flush=True)
    tail = [f"largest P(passed early) {worst:.3f}; target beta + 2 SE = {args.beta + 2 * se:.3f}"]
    if args.oracle:
        tail += oracle_lines(args)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    load = tuple(round(v, 1) for v in os.getloadavg())
    tail.append(f"wall {wall:.0f} s, CPU {cpu:.0f} s, load {load}")
    print("\n".join(tail), flush=True)
    if args.out:
        with open(args.out, "a", encoding="utf-8") as handle:
            handle.write("\n".join(lines + tail) + "\n\n")


if __name__ == "__main__":
    main()
