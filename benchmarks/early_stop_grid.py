"""Early acceptance over the grid of cases: P(passed early) per blind spot, flat-field budget.

Test double: synthetic Bernoulli fields on an N x N grid at base rate ``p``, with (or without)
one square blind spot ``s x s`` at rate ``min(1, p + delta)``, placed uniformly at random, run
stage by stage as ``--pbs-early-stop`` runs them (every cell gets rollouts ``k_{j-1}..k_j - 1``
at stage ``j``). For every run and every look but the last, the acceptance statistic is
computed (batched over runs) and the first look below ``ln beta`` is where the run would pass.
The rejection boundary is left out: a run that fails early cannot pass early, so
"accepted before the last look" bounds P(passed early) from above, and the flat-field budget
share from above too (``benchmarks/early_stop.py`` runs the whole procedure, rejection
included). Printed per case: that share with its Monte Carlo SE for the acceptance as
implemented (``calibrated``, :mod:`pytest_pbs.core.stats.calibrated`, ``--paths`` histories
per shape) and, with ``--compare``, the Ville-bound acceptance before it (``conditional``) on
the same histories (the same seeds give the same histories as the committed output before,
``benchmarks/data/early_stop_grid_before.txt``, whose runs also hold the plug-in ``mixture``);
for a flat field, the mean share of the budget a run uses, with its SE.

    python benchmarks/early_stop_grid.py [--runs 800] [--grids 3 7 14] [--ks 10 20]
        [--bases 0.02 0.15 0.5 0.65] [--stages 10] [--beta 0.04] [--cell-rise 0.5]
        [--rise 0.3] [--max-window 3] [--paths 399] [--compare] [--out FILE]

With ``--oracle`` it prints, for a single-cell +cell-rise spot on 7 x 7 at base 0.15, two
references at a known base rate. The Neyman-Pearson bound: the most any test could pass a
flat field by each look with the spot passed at most beta then, estimated twice (from spot
fields, and by importance sampling from flat fields alone), a lower bound of the flat budget
of any acceptance that covers single cells. And a sequential test that reaches it as far as
a constant boundary can: pass at the first look whose known-rate likelihood ratio is below the
constant that spot fields cross with probability beta (simulated), with its flat budget.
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
from pytest_pbs.core.stats.calibrated import calibrated_acceptance, is_below
from pytest_pbs.core.stats.sequential import DEFAULT_PATHS, stage_bounds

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


def calibrated_statistics(counts: np.ndarray, failures: np.ndarray, shapes, args) -> np.ndarray:
    """``(runs, looks - 1)`` margins ``V - boundary`` of the calibrated acceptance (below 0:
    passes), each run with its own seed (its simulated histories)."""
    looks = counts.shape[0]
    planned = list(counts[: looks - 1])
    out = np.empty((failures.shape[0], looks - 1))
    for run in range(failures.shape[0]):
        values, bounds = calibrated_acceptance(
            list(counts[: looks - 1]),
            list(failures[run, : looks - 1]),
            shapes,
            args.beta,
            args.paths,
            run,
            planned,
        )
        out[run] = [-1.0 if is_below(v, b) else 1.0 for v, b in zip(values, bounds, strict=True)]
    return out


def run_case(
    n: int, k: int, base: float, side: int, delta: float, args: argparse.Namespace
) -> dict[str, float]:
    """P(accepted early) (or budget share, flat) for the acceptances on one case."""
    rng = np.random.default_rng([args.seed, n, k, round(base * 1000), side])
    counts, failures = synthetic_histories(n, k, args.stages, base, side, delta, args.runs, rng)
    looks = counts.shape[0]
    shapes = design_shapes(n, args.max_window, args.rise, args.cell_rise)
    rows = {"new": (calibrated_statistics(counts, failures, shapes, args), 0.0)}
    if args.compare:
        level = interval_level(args.beta, looks)
        old = [
            acceptance_llr(counts[: j + 1], failures[:, : j + 1], shapes, level)
            for j in range(looks - 1)
        ]
        rows["old"] = (np.stack(old, axis=1), math.log(ville_beta(args.beta)))
    ends = np.array([b for _, b in stage_bounds(k, args.stages)], dtype=np.float64) / k
    out: dict[str, float] = {}
    for name, (stats, cut) in rows.items():
        below = stats < cut
        stop = np.where(below.any(axis=1), below.argmax(axis=1), looks - 1)
        out[f"{name}_early"] = float((stop < looks - 1).mean())
        share = ends[np.minimum(stop, looks - 1)]
        out[f"{name}_share"] = float(share.mean())
        out[f"{name}_share_se"] = float(share.std(ddof=1) / math.sqrt(args.runs))
    return out


def _mixture(c: np.ndarray, end: int, base: float, q: float) -> np.ndarray:
    """Log likelihood ratio, known base rate, of a uniformly placed single cell at ``q``."""
    terms = c * math.log(q / base) + (end - c) * math.log((1 - q) / (1 - base))
    top = terms.max(axis=1, keepdims=True)
    return top[:, 0] + np.log(np.exp(terms - top).mean(axis=1))


def oracle_flat_acceptance(
    n: int, k: int, stages: int, base: float, delta: float, beta: float, runs: int, seed: int
) -> tuple[list[float], list[float]]:
    """Per look: the largest P(flat field passed by it) of any test passing a uniformly placed
    single-cell ``+delta`` spot at most ``beta`` then (Neyman-Pearson, base rate known), from
    spot fields (the likelihood ratio's beta-quantile) and by importance sampling from flat
    fields alone (``P_spot(LR <= t) = E_flat[LR 1{LR <= t}]``)."""
    rng = np.random.default_rng([seed, 0x0AC1E])
    q = min(1.0 - 1e-12, base + delta)
    direct, weighted = [], []
    for _, end in stage_bounds(k, stages)[:-1]:
        flat = rng.binomial(end, base, (runs, n * n))
        spot = flat.copy()
        spot[np.arange(runs), rng.integers(0, n * n, runs)] = rng.binomial(end, q, runs)
        cut = np.quantile(_mixture(spot, end, base, q), beta)
        direct.append(float((_mixture(flat, end, base, q) < cut).mean()))
        fresh = rng.binomial(end, base, (runs * 10, n * n))
        ratio = np.sort(np.exp(_mixture(fresh, end, base, q)))
        weighted.append(float(np.searchsorted(np.cumsum(ratio) / ratio.size, beta) / ratio.size))
    return direct, weighted


def known_rate_sequential(
    n: int, k: int, stages: int, base: float, delta: float, beta: float, runs: int, seed: int
) -> float:
    """Flat budget of the known-rate sequential test with a constant boundary: pass at the
    first look whose likelihood ratio is below the constant spot histories cross with
    probability ``beta``."""
    rng = np.random.default_rng([seed, 0x5E0])
    q = min(1.0 - 1e-12, base + delta)
    bounds = stage_bounds(k, stages)
    sizes = [b - a for a, b in bounds[:-1]]

    def path(spot: bool) -> np.ndarray:
        rates = np.full((runs, n * n), base)
        if spot:
            rates[np.arange(runs), rng.integers(0, n * n, runs)] = q
        cum = np.cumsum([rng.binomial(size, rates) for size in sizes], axis=0)
        return np.stack(
            [_mixture(c, b, base, q) for c, (_, b) in zip(cum, bounds[:-1], strict=True)],
            axis=1,
        )

    cut = np.quantile(path(True).min(axis=1), beta)
    below = path(False) < cut
    ends = np.array([b for _, b in bounds], dtype=np.float64) / k
    stop = np.where(below.any(axis=1), below.argmax(axis=1), len(bounds) - 1)
    return float(ends[stop].mean())


def case_row(n: int, k: int, base: float, side: int, delta: float, args) -> tuple[str, float]:
    """One table row and the case's P(passed early) (0 for a flat field)."""
    r = run_case(n, k, base, side, delta, args)
    names = ["new", "old"] if args.compare else ["new"]
    if side == 0:
        cells = [f"{r[f'{m}_share']:.3f} ({r[f'{m}_share_se']:.3f})" for m in names]
        blanks = ["-"] * len(names)
        return f"| {n} | {k} | {base:g} | flat | {' | '.join(blanks + cells)} |", 0.0
    cells = []
    for m in names:
        v = r[f"{m}_early"]
        cells.append(f"{v:.3f} ({math.sqrt(max(v, 1e-9) * (1 - v) / args.runs):.3f})")
    blanks = [""] * len(names)
    row = f"| {n} | {k} | {base:g} | {side}x{side} +{delta:g} | {' | '.join(cells + blanks)} |"
    return row, r["new_early"]


def oracle_lines(args: argparse.Namespace) -> list[str]:
    """The Neyman-Pearson bound on the flat budget, per K, and the known-rate sequential test."""
    lines = []
    for k in args.ks:
        ends = [b / k for _, b in stage_bounds(k, args.stages)]
        direct, weighted = oracle_flat_acceptance(
            7, k, args.stages, 0.15, args.cell_rise, args.beta, 20000, args.seed
        )
        shares = [
            ends[0] + sum((1 - a) * (ends[i + 1] - ends[i]) for i, a in enumerate(bound))
            for bound in (direct, weighted)
        ]
        sequential = known_rate_sequential(
            7, k, args.stages, 0.15, args.cell_rise, args.beta, 20000, args.seed
        )
        lines.append(
            f"oracle (7x7, K {k}, base 0.15 known, 1x1 +{args.cell_rise:g}): most a flat field "
            f"can pass by each look {[round(a, 3) for a in direct]} (importance sampling: "
            f"{[round(a, 3) for a in weighted]}); flat budget share >= {shares[0]:.3f} "
            f"({shares[1]:.3f}); the known-rate sequential test with a constant boundary uses "
            f"{sequential:.3f}"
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
    parser.add_argument("--paths", type=int, default=DEFAULT_PATHS)
    parser.add_argument("--compare", action="store_true", help="also the Ville bound before")
    parser.add_argument("--oracle", action="store_true")
    parser.add_argument("--out")
    args = parser.parse_args()
    wall, cpu = time.perf_counter(), time.process_time()
    se = math.sqrt(args.beta * (1 - args.beta) / args.runs)
    names = ["calibrated", "before: conditional"] if args.compare else ["calibrated"]
    head = [f"P(passed early) {m} (SE)" for m in names]
    head += [f"flat budget share {m} (SE)" for m in names]
    lines = [
        f"early acceptance, {args.stages} stages, beta {args.beta:g}, family: squares 1x1 "
        f"+{args.cell_rise:g} (0: none), 2x2 .. {args.max_window}x{args.max_window} "
        f"+{args.rise:g} (sides < N); {args.runs} runs per case, M = {args.paths}; "
        f"SE at beta {se:.4f}",
        "| N | K | base | spot | " + " | ".join(head) + " |",
        "|---|---|---|---|" + "---|" * len(head),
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
