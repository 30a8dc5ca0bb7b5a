"""The report's detectable rises against the scan's simulated power at them, W = 1, 2, 3.

Test double: synthetic Bernoulli fields, K rollouts per cell on an N x N grid at base rate
``--base``. For each largest window side W: the critical LLR of one flat field's scan (R
permutations), the report's figures (:func:`pytest_pbs.core.stats.power.power_figures`) at
that critical LLR, then ``--runs`` fields with a blind spot (1 cell or 2x2, uniformly placed)
at the reported rise above the background, and the share whose largest window LLR (the
windows of side <= W) exceeds the critical LLR. "before" is the 2x2 figure computed as if the
2x2 window were scored whatever W (what the report said before). Seeded; a script, not a test.

    python benchmarks/power_check.py [--runs 2000] [--grid 7] [--k 10] [--base 0.15]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from pytest_pbs.core.stats.power import detectable_rise, power_figures
from pytest_pbs.core.stats.selection import scan_counts, window_llrs


def simulated_power(
    counts: np.ndarray,
    base: float,
    rise: float,
    spot: int,
    max_window: int,
    critical: float,
    runs: int,
    rng: np.random.Generator,
) -> float:
    """Share of ``runs`` fields with an ``spot x spot`` blind spot ``+rise`` the scan sees."""
    n = counts.shape[0]
    found = 0
    for _ in range(runs):
        rates = np.full((n, n), base)
        row, col = (int(v) for v in rng.integers(0, n - spot + 1, 2))
        rates[row : row + spot, col : col + spot] = min(1.0, base + rise)
        found += window_llrs(counts, rng.binomial(counts, rates), max_window)[1].max() > critical
    return found / runs


def main() -> None:
    """Print the power check table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=2000)
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--base", type=float, default=0.15)
    parser.add_argument("--permutations", type=int, default=999)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    wall, cpu = time.perf_counter(), time.process_time()
    counts = np.full((args.grid, args.grid), args.k)
    se = math.sqrt(0.8 * 0.2 / args.runs)
    print(
        f"power check: {args.grid}x{args.grid}, K = {args.k}, base {args.base:g}, "
        f"R = {args.permutations}, {args.runs} fields per row; SE at 0.8: {se:.3f}\n"
        "| W | critical LLR | spot | reported rise | simulated power (SE) | "
        "before: reported 2x2 rise | its simulated power (SE) |\n|---|---|---|---|---|---|---|"
    )
    for max_window in (1, 2, 3):
        rng = np.random.default_rng([args.seed, max_window])
        flat = rng.binomial(counts, args.base)
        critical = scan_counts(
            counts, flat, max_window=max_window, permutations=args.permutations, rng=rng
        ).critical_llr
        figures = power_figures(counts, flat, critical, max_window)
        assert figures is not None
        for spot, rise in ((1, figures.rise_1cell), (2, figures.rise_2x2)):
            if rise is None:
                print(f"| {max_window} | {critical:.3f} | {spot}x{spot} | none | | | |")
                continue
            power = simulated_power(
                counts, figures.fr, rise, spot, max_window, critical, args.runs, rng
            )
            before = ""
            if spot == 2:
                n_in = 4 * args.k
                old = detectable_rise(figures.fr, n_in, int(counts.sum()) - n_in, critical)
                if old is not None:
                    old_power = simulated_power(
                        counts, figures.fr, old, 2, max_window, critical, args.runs, rng
                    )
                    old_se = math.sqrt(old_power * (1 - old_power) / args.runs)
                    before = f"+{old:.3f} | {old_power:.3f} ({old_se:.3f})"
            p_se = math.sqrt(power * (1 - power) / args.runs)
            print(
                f"| {max_window} | {critical:.3f} | {spot}x{spot} | +{rise:.3f} | "
                f"{power:.3f} ({p_se:.3f}) | {before or '(same) |'} |",
                flush=True,
            )
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(f"wall {wall:.0f} s, CPU {cpu:.0f} s, load {tuple(round(v, 1) for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
