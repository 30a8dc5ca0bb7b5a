"""Calibration of the baseline gate and the per-cell compare: false alarms and power by simulation.

Every case draws pairs of runs (baseline, candidate) on a 7x7 grid with K = 20 rollouts per
cell (test double: Bernoulli outcomes from a synthetic failure field, base rate 0.15, a known
2x2 blind spot at 0.55), analyses both with the product code (``analyze`` -> ``report_dict``),
and gates the candidate against the baseline exactly as ``pytest-pbs compare`` and
``--pbs-baseline`` do (``gate_against_baseline`` and ``compare_cells`` on the report dicts).

Cases (200 pairs each by default):

- ``same policy, other seed``: both runs from the same field, independent run seeds: the gate
  must fail at most alpha of the pairs (false alarms) under every selection rule;
- ``same policy, same seed``: the same run seed, so positions and rollout seeds match and the
  outcomes are paired; the candidate reuses the baseline's outcome noise with probability
  ``c`` (the coupling, a synthetic stand-in for how much a deterministic simulator repeats
  itself: c = 1 gives identical outcomes wherever the failure probability did not change);
- ``new 2x2 +0.45``: the candidate gains a 2x2 blind spot at 0.60 away from the known one;
- ``known 0.55->0.95``: the known blind spot worsens;
- ``worse everywhere +0.15``: every cell rises by 0.15 (a global FR rise, not a region rise);
- ``one cell +0.30``: one cell rises 0.15 -> 0.45, paired (c = 1 and c = 0.5) and
  independent (per-cell compare; its family-wise false alarms are the other cells flagged).

Selection rules: significant, top:7, kneedle, mixture. For top:7 and kneedle the scan block of
the report (``scan_p``, ``scan``) is the one of the same run analysed under ``significant``: the
scan does not depend on the rule, and this halves the run time. Seeded and reproducible; a
script, not a test.

    python benchmarks/gate_calibration.py [--pairs 200] [--permutations 999] [--seed 0]
        [--cases 0,2]
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.regression import RunSummary, compare_cells, gate_against_baseline
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.report.json_report import report_dict

N = 7
K = 20
BASE = 0.15
KNOWN = (1, 1)  # lower-left cell of the known 2x2 blind spot
KNOWN_RATE = 0.55
RULES = ("significant", "top:7", "kneedle", "mixture")
GRID = Grid(Workspace(0.0, 1.0, 0.0, 1.0), N)


def known_field() -> np.ndarray:
    """The baseline's synthetic failure field: base rate, known 2x2 blind spot."""
    field = np.full((N, N), BASE)
    r, c = KNOWN
    field[r : r + 2, c : c + 2] = KNOWN_RATE
    return field


def far_corner(rng: np.random.Generator) -> tuple[int, int]:
    """A 2x2 lower-left corner that neither overlaps nor touches the known blind spot."""
    r0, c0 = KNOWN
    while True:
        r, c = (int(v) for v in rng.integers(0, N - 1, size=2))
        if r > r0 + 2 or r + 1 < r0 - 1 or c > c0 + 2 or c + 1 < c0 - 1:
            return r, c


@dataclass(frozen=True)
class Draws:
    """One run's rollouts: per-rollout cell, position, noise and outcome (row-major, then k)."""

    cells: np.ndarray
    x: np.ndarray
    y: np.ndarray
    noise: np.ndarray


def synthetic_draws(rng: np.random.Generator) -> Draws:
    """Test double: K uniform positions per cell and their outcome noise."""
    cells = np.repeat(np.arange(N * N), K)
    rows, cols = np.divmod(cells, N)
    return Draws(
        cells,
        (cols + rng.random(cells.size)) / N,
        (rows + rng.random(cells.size)) / N,
        rng.random(cells.size),
    )


def synthetic_records(draws: Draws, field: np.ndarray, run_seed: int) -> list[RolloutRecord]:
    """Records of one run: ``failed = noise < field[cell]``; rollout seeds from (seed, cell, k)."""
    failed = draws.noise < field.ravel()[draws.cells]
    ks = np.tile(np.arange(K), N * N)
    return [
        RolloutRecord(
            x=float(x),
            y=float(y),
            failed=bool(f),
            seed=run_seed * 100_000 + int(cell) * K + int(k),
            cell=(int(cell) // N, int(cell) % N),
            k=int(k),
        )
        for x, y, f, cell, k in zip(draws.x, draws.y, failed, draws.cells, ks, strict=True)
    ]


def reports(records: list[RolloutRecord], seed: int, permutations: int) -> dict[str, Any]:
    """The report dict of one run under every rule (the scan block shared, see the docstring)."""
    out: dict[str, Any] = {}
    full = report_dict(
        analyze(records, GRID, select="significant", seed=seed, permutations=permutations)
    )
    out["significant"] = full
    for rule in ("top:7", "kneedle"):
        cheap = report_dict(analyze(records, GRID, select=rule, seed=seed, permutations=0))
        for key in ("scan_p", "scan", "max_window", "power", "status"):
            if key in full:
                cheap[key] = full[key]
        out[rule] = cheap
    out["mixture"] = report_dict(
        analyze(records, GRID, select="mixture", seed=seed, permutations=permutations)
    )
    return out


@dataclass(frozen=True)
class Case:
    """A calibration case: how the candidate's field and pairing are drawn."""

    name: str
    target: str
    candidate: Callable[[np.random.Generator], tuple[np.ndarray, tuple[int, int] | None]]
    paired: bool
    gate: bool
    coupling: float = 1.0


def _same(rng: np.random.Generator) -> tuple[np.ndarray, tuple[int, int] | None]:
    return known_field(), None


def _new(rng: np.random.Generator) -> tuple[np.ndarray, tuple[int, int] | None]:
    field = known_field()
    r, c = far_corner(rng)
    field[r : r + 2, c : c + 2] = BASE + 0.45
    return field, None


def _known_rise(rng: np.random.Generator) -> tuple[np.ndarray, tuple[int, int] | None]:
    field = known_field()
    r, c = KNOWN
    field[r : r + 2, c : c + 2] = 0.95
    return field, None


def _worse(rng: np.random.Generator) -> tuple[np.ndarray, tuple[int, int] | None]:
    return known_field() + 0.15, None


def _one_cell(rng: np.random.Generator) -> tuple[np.ndarray, tuple[int, int] | None]:
    field = known_field()
    while True:
        r, c = (int(v) for v in rng.integers(0, N, size=2))
        if field[r, c] == BASE:
            field[r, c] = BASE + 0.30
            return field, (r, c)


CASES = (
    Case("same policy, other seed", "gate fails <= alpha", _same, False, True),
    Case("same policy, same seed c=0.5", "gate fails <= alpha", _same, True, True, 0.5),
    Case("new 2x2 +0.45", "gate fails >= 0.90", _new, False, True),
    Case("known 0.55->0.95", "gate fails >= 0.80", _known_rise, False, True),
    Case("worse everywhere +0.15", "region rise rare", _worse, False, True),
    Case("one cell +0.30, paired c=1", "cell flagged >= 0.50", _one_cell, True, False, 1.0),
    Case("one cell +0.30, paired c=0.5", "(sensitivity)", _one_cell, True, False, 0.5),
    Case("one cell +0.30, independent", "(reference)", _one_cell, False, False),
)


def run_case(case: Case, pairs: int, permutations: int, seed: int) -> dict[str, Any]:
    """Gate and per-cell results of ``pairs`` simulated pairs of one case."""
    gate_fail = {rule: 0 for rule in RULES}
    region_rise = {rule: 0 for rule in RULES}
    cell_hit = 0
    cell_false = 0
    tests: set[str] = set()
    for pair in range(pairs):
        rng = np.random.default_rng([seed, CASES.index(case), pair])
        field, changed = case.candidate(rng)
        base_seed = 2 * pair + 1
        cand_seed = base_seed if case.paired else 2 * pair + 2
        base_draws = synthetic_draws(rng)
        if case.paired:
            fresh = rng.random(base_draws.noise.size)
            keep = rng.random(base_draws.noise.size) < case.coupling
            cand_draws = Draws(
                base_draws.cells,
                base_draws.x,
                base_draws.y,
                np.where(keep, base_draws.noise, fresh),
            )
        else:
            cand_draws = synthetic_draws(rng)
        base_records = synthetic_records(base_draws, known_field(), base_seed)
        cand_records = synthetic_records(cand_draws, field, cand_seed)
        rules = RULES if case.gate else ("significant",)
        if case.gate:
            base_reports = reports(base_records, base_seed, permutations)
            cand_reports = reports(cand_records, cand_seed, permutations)
        else:
            base_reports = {
                "significant": report_dict(
                    analyze(base_records, GRID, seed=base_seed, permutations=0)
                )
            }
            cand_reports = {
                "significant": report_dict(
                    analyze(cand_records, GRID, seed=cand_seed, permutations=0)
                )
            }
        for rule in rules:
            before = RunSummary.from_report(base_reports[rule], "baseline")
            after = RunSummary.from_report(cand_reports[rule], "candidate")
            if case.gate:
                gate = gate_against_baseline(after, before, 0.05)
                gate_fail[rule] += not gate.passed
                region_rise[rule] += any(s.status == "rise" for s in gate.regions)
            else:
                changes = compare_cells(before, after, 0.05)
                flagged = {(c.row, c.col) for c in changes if c.regression}
                tests.update(str(getattr(c, "test", "Fisher exact")) for c in changes)
                cell_hit += changed in flagged
                cell_false += bool(flagged - {changed})
    return {
        "gate_fail": {r: gate_fail[r] / pairs for r in RULES},
        "region_rise": {r: region_rise[r] / pairs for r in RULES},
        "cell_hit": cell_hit / pairs,
        "cell_false": cell_false / pairs,
        "tests": sorted(tests),
    }


def main() -> None:
    """Run every case and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=200)
    parser.add_argument("--permutations", type=int, default=999)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cases", default="", help="comma-separated case indices (default all)")
    args = parser.parse_args()
    chosen = [CASES[int(i)] for i in args.cases.split(",")] if args.cases else list(CASES)
    start, cpu = time.perf_counter(), time.process_time()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(
        f"gate calibration: {N}x{N} grid, K = {K}, base {BASE}, known 2x2 at {KNOWN_RATE}, "
        f"alpha 0.05, R = {args.permutations}, {args.pairs} pairs per case; binomial SE at "
        f"0.05 = {np.sqrt(0.05 * 0.95 / args.pairs):.3f}"
    )
    header = f"{'case':30s} {'target':22s} " + " ".join(f"{r:>11s}" for r in RULES)
    print(header)
    for case in chosen:
        result = run_case(case, args.pairs, args.permutations, args.seed)
        if case.gate:
            gate = " ".join(f"{result['gate_fail'][r]:>11.3f}" for r in RULES)
            print(f"{case.name:30s} {case.target:22s} {gate}   (gate fails)")
            rise = " ".join(f"{result['region_rise'][r]:>11.3f}" for r in RULES)
            print(f"{'':30s} {'':22s} {rise}   (a known region 'rise')")
        else:
            print(
                f"{case.name:30s} {case.target:22s} cell flagged {result['cell_hit']:.3f}, "
                f"family-wise false alarm {result['cell_false']:.3f} "
                f"[{'; '.join(result['tests'])}]"
            )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"wall {time.perf_counter() - start:.1f} s, CPU {time.process_time() - cpu:.1f} s, "
        f"peak RSS {peak:.0f} MiB"
    )


if __name__ == "__main__":
    main()
