"""False alarms and power of the factor tests, by simulation (docs/factors-simulation.md).

Test double: a synthetic failure field on a 7 x 7 grid (base rate 0.15, a 2 x 2 blind spot at
0.5), crossed with one factor of L levels, K rollouts per (cell, level), drawn independently.
Scenarios:

* ``null``: the factor does nothing (every level the same field) -> rejection rate ~ alpha;
* ``local``: the blind spot is gone at the last level (only 4 of 49 cells differ);
* ``moved``: at the last level the blind spot sits elsewhere (same overall rate);
* ``shift``: every cell's rate rises by 0.1 at the last level;
* ``logit``: every cell's log odds rise by 1 at the last level (a main effect with no
  interaction: the interaction test's null holds).

The interaction column is the exact conditional test given both margins; ``bootstrap`` is the
conditional parametric bootstrap it replaced, on the same tables.

For each: the share of runs whose ``any`` / ``main`` / ``interaction`` p-value and the
factor's p-value ``min(1, 2 min(any, main))`` are at most alpha, next to the chi-square
versions of the same statistics. A script, not a test: it asserts nothing.

    python benchmarks/factor_tests.py [--sims 300] [--power-sims 100] [--replicates 49]
        [--out FILE.md]
"""

from __future__ import annotations

import argparse
import os
import time
import zlib
from pathlib import Path

import numpy as np

from pytest_pbs.core.stats.factors import additive_deviance, conditional_draw, factor_test

N = 7
BASE, SPOT = 0.15, 0.5


def synthetic_failure_field(scenario: str, levels: int) -> np.ndarray:
    """``(N*N) x L`` failure probabilities of one scenario."""
    field = np.full((N, N), BASE)
    field[1:3, 1:3] = SPOT
    p = np.repeat(field.reshape(-1, 1), levels, axis=1)
    last = p[:, -1].reshape(N, N)
    if scenario == "local":
        last[1:3, 1:3] = BASE
    elif scenario == "moved":
        last[1:3, 1:3] = BASE
        last[4:6, 4:6] = SPOT
    elif scenario == "shift":
        last += 0.1
    elif scenario == "logit":
        last[:] = 1 / (1 + np.exp(-(np.log(last / (1 - last)) + 1.0)))
    elif scenario != "null":
        raise ValueError(scenario)
    p[:, -1] = last.reshape(-1)
    return p


def bootstrap_interaction_p(
    n: np.ndarray, f: np.ndarray, replicates: int, rng: np.random.Generator
) -> float:
    """The interaction p-value as computed before: conditional parametric bootstrap at the
    fitted additive model (informative strata only, as ``factor_test`` drops the rest)."""
    rows_n, rows_f = n.sum(axis=1), f.sum(axis=1)
    keep = (rows_f > 0) & (rows_f < rows_n)
    n_, f_ = n[keep], f[keep]
    if n_.shape[0] == 0:
        return 1.0
    observed, fitted = additive_deviance(n_, f_)
    totals = f_.sum(axis=1)
    hits = sum(
        additive_deviance(n_, conditional_draw(n_, fitted, totals, rng))[0] >= observed - 1e-9
        for _ in range(replicates)
    )
    return (1 + hits) / (replicates + 1)


def run(
    scenario: str, levels: int, k: int, sims: int, replicates: int, alpha: float, seed: int
) -> dict[str, float]:
    rng = np.random.default_rng([seed, levels, k, zlib.crc32(scenario.encode())])
    p = synthetic_failure_field(scenario, levels)
    n = np.full(p.shape, k)
    hits = dict.fromkeys(
        [
            "any",
            "main",
            "interaction",
            "factor",
            "any_chi2",
            "main_chi2",
            "interaction_chi2",
            "bootstrap",
        ],
        0,
    )
    for _ in range(sims):
        failures = rng.binomial(n, p)
        result = factor_test(n, failures, replicates=replicates, rng=rng)
        hits["bootstrap"] += bootstrap_interaction_p(n, failures, replicates, rng) <= alpha
        hits["any"] += result.any_p <= alpha
        hits["main"] += result.main_p <= alpha
        hits["interaction"] += result.interaction_p <= alpha
        hits["factor"] += min(1.0, 2 * min(result.any_p, result.main_p)) <= alpha
        hits["any_chi2"] += result.any_p_chi2 <= alpha
        hits["main_chi2"] += result.main_p_chi2 <= alpha
        hits["interaction_chi2"] += result.interaction_p_chi2 <= alpha
    return {key: value / sims for key, value in hits.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sims", type=int, default=300, help="runs per null row")
    parser.add_argument("--power-sims", type=int, default=100, help="runs per power row")
    parser.add_argument("--replicates", type=int, default=49)
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--scenarios", nargs="+", default=["null", "logit", "local", "moved", "shift"]
    )
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    wall, cpu = time.perf_counter(), time.process_time()
    lines = [
        f"7 x 7 grid, base FR {BASE}, 2 x 2 blind spot at {SPOT}; {args.sims} simulated runs "
        f"per null row, {args.power_sims} per power row, R = {args.replicates}, alpha = "
        f"{args.alpha}; rejection rates (binomial standard error at 0.05 over {args.sims} runs: "
        f"{np.sqrt(0.05 * 0.95 / args.sims):.3f}).",
        "",
        "| scenario | L | K | runs | any | main | by-position (exact, SE) | before: bootstrap "
        "(SE) | factor p | any chi2 | main chi2 | by-position chi2 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for scenario in args.scenarios:
        for levels, k in ((2, 4), (3, 6)):
            sims = args.sims if scenario in ("null", "logit") else args.power_sims
            r = run(scenario, levels, k, sims, args.replicates, args.alpha, args.seed)
            se_i = np.sqrt(max(r["interaction"], 1e-9) * (1 - r["interaction"]) / sims)
            se_b = np.sqrt(max(r["bootstrap"], 1e-9) * (1 - r["bootstrap"]) / sims)
            lines.append(
                f"| {scenario} | {levels} | {k} | {sims} | {r['any']:.3f} | {r['main']:.3f} | "
                f"{r['interaction']:.3f} ({se_i:.3f}) | {r['bootstrap']:.3f} ({se_b:.3f}) | "
                f"{r['factor']:.3f} | {r['any_chi2']:.3f} | "
                f"{r['main_chi2']:.3f} | {r['interaction_chi2']:.3f} |"
            )
            print(lines[-1], flush=True)
    load = os.getloadavg()
    lines += [
        "",
        f"wall {time.perf_counter() - wall:.0f} s, CPU {time.process_time() - cpu:.0f} s of "
        f"this process; load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} on "
        f"{os.cpu_count()} cores.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
