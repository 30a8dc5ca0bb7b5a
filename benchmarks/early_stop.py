"""Early decision (``--pbs-early-stop``) against the full-budget run, simulated.

Each run draws a synthetic failure field (test double: Bernoulli rollouts on an N x N grid,
base failure rate ``--base``, optionally a planted 2x2 blind spot ``+lift`` at a random
position), stage by stage exactly as the plugin runs it (every cell gets rollouts
``k_{j-1}..k_j - 1`` at stage ``j``), and decides with
:func:`pytest_pbs.core.stats.sequential.sequential_looks`. The same field's full ``K``
rollouts are also gated the fixed-sample way (scan p ``<= alpha``, ``R`` permutations), so
early and full decisions are paired. Prints, per case: the share of runs that failed (false
alarms on a flat field, power on a blind spot) early and full, the mean share of the budget
used, and the stage the runs stopped at. Seeded and reproducible; a script, not a test.

    python benchmarks/early_stop.py [--runs 1000] [--grid 7] [--k 20] [--base 0.15]
        [--stages 10] [--spending pocock] [--acceptance calibrated] [--rise 0.3] [--beta 0.04]
        [--alternatives 399] [--out FILE]

The defaults are the plugin's (``--pbs-early-stop``, the ``calibrated`` acceptance of
``core/stats/calibrated.py``); ``--acceptance conditional`` is the Ville-bound acceptance
before it, ``--acceptance mixture`` the plug-in 2x2 design before that and
``--stages 5 --acceptance scan --rise 0.25 --beta 0.03 --alternatives 200`` the first one.
``benchmarks/early_stop_grid.py`` runs the acceptance alone over the whole grid of cases.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections import Counter

import numpy as np

from pytest_pbs.core.stats.selection import scan_counts
from pytest_pbs.core.stats.sequential import (
    ACCEPTANCE,
    DEFAULT_ACCEPTANCE,
    DEFAULT_BETA,
    DEFAULT_PATHS,
    DEFAULT_RISE,
    DEFAULT_STAGES,
    SequentialDesign,
    sequential_looks,
)


def synthetic_stage_field(
    n: int,
    bounds: list[tuple[int, int]],
    base: float,
    lift: float,
    rng: np.random.Generator,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Test double: per-stage ``(counts, failures)`` of a field with a 2x2 spot (if lift)."""
    rates = np.full((n, n), base)
    if lift > 0:
        row, col = (int(v) for v in rng.integers(0, n - 1, 2))
        rates[row : row + 2, col : col + 2] = min(1.0, base + lift)
    stages = []
    for start, end in bounds:
        counts = np.full((n, n), end - start, dtype=np.int64)
        stages.append((counts, rng.binomial(counts, rates).astype(np.int64)))
    return stages


def run_case(
    lift: float, args: argparse.Namespace, design: SequentialDesign
) -> dict[str, float | Counter[int]]:
    """``runs`` fields of one case: early and full decisions, budget used, stop stages."""
    rng = np.random.default_rng(np.random.SeedSequence([args.seed, round(lift * 1000)]))
    bounds = design.bounds
    budget = args.grid**2 * args.k
    early_fail = full_fail = passed_early = 0
    lost: list[int] = []
    used: list[int] = []
    stops: Counter[int] = Counter()
    for run in range(args.runs):
        stages = synthetic_stage_field(args.grid, bounds, args.base, lift, rng)
        looks = sequential_looks(stages, design, seed=run)
        last = looks[-1]
        early_fail += last.decision == "fail"
        passed_early += last.decision == "pass" and last.stage < len(bounds)
        used.append(last.n_rollouts)
        stops[last.stage] += 1
        counts = sum(s[0] for s in stages)
        failures = sum(s[1] for s in stages)
        full = scan_counts(
            counts,
            failures,
            max_window=args.max_window,
            permutations=args.permutations,
            alpha=args.alpha,
            rng=np.random.default_rng(np.random.SeedSequence([run, 0x5CA7])),
            max_steps=1,
        )
        full_fail += full.p_value <= args.alpha
        lost.append(int(full.p_value <= args.alpha) - int(last.decision == "fail"))
    return {
        "early_fail": early_fail / args.runs,
        "full_fail": full_fail / args.runs,
        # paired on the same fields: SE of (full - early)
        "loss_se": float(np.std(lost, ddof=1)) / math.sqrt(args.runs) if args.runs > 1 else 0.0,
        "passed_early": passed_early / args.runs,
        "budget_share": float(np.mean(used)) / budget,
        "share_se": float(np.std(used, ddof=1)) / budget / math.sqrt(args.runs)
        if args.runs > 1
        else 0.0,
        "stops": stops,
    }


def main() -> None:
    """Run the flat and the blind-spot case and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1000)
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--k", type=int, default=20)
    parser.add_argument("--base", type=float, default=0.15)
    parser.add_argument("--lift", type=float, default=0.3)
    parser.add_argument("--stages", type=int, default=DEFAULT_STAGES)
    parser.add_argument("--spending", default="pocock")
    parser.add_argument("--acceptance", choices=ACCEPTANCE, default=DEFAULT_ACCEPTANCE)
    parser.add_argument("--rise", type=float, default=DEFAULT_RISE)
    parser.add_argument("--beta", type=float, default=DEFAULT_BETA)
    parser.add_argument(
        "--alternatives", type=int, default=DEFAULT_PATHS, help="M (calibrated and scan)"
    )
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--permutations", type=int, default=999)
    parser.add_argument("--max-window", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="also append the table to this file")
    args = parser.parse_args()
    design = SequentialDesign(
        stages=args.stages,
        k=args.k,
        alpha=args.alpha,
        permutations=args.permutations,
        max_window=args.max_window,
        spending=args.spending,
        rise=args.rise,
        beta=args.beta,
        alternatives=args.alternatives,
        acceptance=args.acceptance,
    )
    wall, cpu = time.perf_counter(), time.process_time()
    rows = [("flat field", 0.0), (f"2x2 blind spot +{args.lift:g}", args.lift)]
    results = [run_case(lift, args, design) for _, lift in rows]
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    lines = [
        f"early stop, {args.grid}x{args.grid} grid, K = {args.k}, base FR {args.base:g}, "
        f"{len(design.bounds)} stages {design.bounds}, {args.spending} alpha spending, "
        f"alpha {args.alpha:g}, R = {args.permutations}, {args.acceptance} acceptance "
        f"(squares +{args.rise:g}, single cells +{design.cell_rise:g} for calibrated and "
        f"conditional) with beta {args.beta:g}"
        f"{f' (M = {args.alternatives})' if args.acceptance in ('scan', 'calibrated') else ''}; "
        f"{args.runs} runs per case",
        "| case | fails (early stop) | fails (full budget) | full - early (paired SE) | "
        "passed before the last stage | mean share of budget used | "
        "runs stopped at stage 1, 2, ... |",
        "|---|---|---|---|---|---|---|",
    ]
    for (name, _), result in zip(rows, results, strict=True):
        stops = result["stops"]
        assert isinstance(stops, Counter)
        spread = ", ".join(str(stops.get(s, 0)) for s in range(1, len(design.bounds) + 1))
        se = math.sqrt(float(result["early_fail"]) * (1 - float(result["early_fail"])) / args.runs)
        loss = float(result["full_fail"]) - float(result["early_fail"])
        lines.append(
            f"| {name} | {result['early_fail']:.3f} (SE {se:.3f}) | {result['full_fail']:.3f} | "
            f"{loss:+.3f} ({result['loss_se']:.3f}) | {result['passed_early']:.3f} | "
            f"{result['budget_share']:.3f} (SE {result['share_se']:.3f}) | {spread} |"
        )
    lines.append(
        f"wall {wall:.0f} s, CPU {cpu:.0f} s, load {tuple(round(v, 1) for v in os.getloadavg())}"
    )
    text = "\n".join(lines)
    print(text, flush=True)
    if args.out:
        with open(args.out, "a", encoding="utf-8") as handle:
            handle.write(text + "\n\n")


if __name__ == "__main__":
    main()
