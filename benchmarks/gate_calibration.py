"""Calibration of the baseline gate and the per-cell compare: false alarms and power by simulation.

Every case draws pairs of runs (baseline, candidate) from synthetic failure fields (test
doubles, ``gate_cases.py``), analyses both with the product code (``analyze`` ->
``report_dict``) under each selection rule, and gates the candidate against the baseline
exactly as ``pytest-pbs compare`` and ``--pbs-baseline`` do (``gate_against_baseline`` and
``compare_cells`` on the report dicts). Rates come with their binomial Monte Carlo standard
error; a null whose false-alarm rate exceeds alpha + 2 SE is marked ``OVER``.

Nulls (the same policy in both runs; the gate must fail at most alpha of the pairs): the
reference case (7x7, K = 20, base 0.15, a known 2x2 at 0.55), the same run seed (paired,
coupling 0.5 and 0.9), a 2x2 spot at 0.35 or 0.30 that the baseline's scan may miss (also
given: the share the baseline missed, and the false alarms among those pairs), cell rates
varying without spatial pattern, a gradient 0.08-0.22, K = 2, 14 x 14 at K = 10, 12 cells
missing from the baseline on the gradient, 6 cells missing from each run, and a known spot that
shrank (fewer failures is no regression). Changes: a new 2x2 +0.45 away from the known spot,
an adjacent (grown) 2x2 at +0.45 and +0.30, an adjacent 1x2 at +0.45, the known spot shifted by
one and two cells, the known spot worsening 0.55 -> 0.95, worse everywhere +0.15 (a global
rise: a "new", "grew" or "rise" label there is a mislabel), and the per-cell compare's one
cell +0.30. Seeded and reproducible; a script, not a test. It runs on an older checkout too
(``PYTHONPATH=old/tree``: it then imports ``pytest_pbs.core.regression``), which is how the
"before" table was made.

    nice -n 10 python benchmarks/gate_calibration.py [--pairs 500] [--power-pairs 200]
        [--permutations 999] [--seed 0] [--cases 0,2] [--rules significant,top:7]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from gate_cases import (
    BASE,
    RULES,
    Case,
    Pair,
    known_field,
    run_pair,
    spot,
)

try:
    from pytest_pbs.core.gate import RunSummary, compare_cells, gate_against_baseline
except ImportError:  # an older checkout
    from pytest_pbs.core.regression import (  # type: ignore[no-redef]
        RunSummary,
        compare_cells,
        gate_against_baseline,
    )

ALPHA = 0.05
KNOWN = frozenset({(1, 1), (1, 2), (2, 1), (2, 2)})


def _same(rng: np.random.Generator) -> Pair:
    return Pair(known_field(), known_field())


def _same_at(n: int) -> Callable[[np.random.Generator], Pair]:
    return lambda rng: Pair(known_field(n), known_field(n))


def _missed(rate: float) -> Callable[[np.random.Generator], Pair]:
    def draw(rng: np.random.Generator) -> Pair:
        field = spot(7, (1, 1), (2, 2), rate)
        return Pair(field, field, watch=KNOWN)

    return draw


def _heterogeneous(rng: np.random.Generator) -> Pair:
    field = rng.beta(1.5, 8.0, size=(7, 7))
    return Pair(field, field)


def _gradient() -> np.ndarray:
    return np.tile(np.linspace(0.08, 0.22, 7), (7, 1))


def _gradient_pair(rng: np.random.Generator) -> Pair:
    return Pair(_gradient(), _gradient())


def _random_cells(rng: np.random.Generator, count: int, n: int = 7) -> np.ndarray:
    mask = np.zeros(n * n, dtype=bool)
    mask[rng.choice(n * n, size=count, replace=False)] = True
    return mask.reshape(n, n)


def _missing_gradient(rng: np.random.Generator) -> Pair:
    return Pair(_gradient(), _gradient(), missing_before=_random_cells(rng, 12))


def _missing_both(rng: np.random.Generator) -> Pair:
    return Pair(
        known_field(),
        known_field(),
        missing_before=_random_cells(rng, 6),
        missing_after=_random_cells(rng, 6),
    )


def _shrunk(rng: np.random.Generator) -> Pair:
    return Pair(known_field(), spot(7, (1, 2), (2, 1), 0.55))


def _far_corner(rng: np.random.Generator) -> tuple[int, int]:
    """A 2x2 lower-left corner that neither overlaps nor touches the known blind spot."""
    while True:
        r, c = (int(v) for v in rng.integers(0, 6, size=2))
        if r > 3 or r + 1 < 0 or c > 3 or c + 1 < 0:
            return r, c


def _new(rng: np.random.Generator) -> Pair:
    after = known_field()
    r, c = _far_corner(rng)
    after[r : r + 2, c : c + 2] = BASE + 0.45
    return Pair(known_field(), after)


def _grown(rise: float, size: tuple[int, int] = (2, 2)) -> Callable[[np.random.Generator], Pair]:
    def draw(rng: np.random.Generator) -> Pair:
        after = known_field()
        after[1 : 1 + size[0], 3 : 3 + size[1]] = BASE + rise
        return Pair(known_field(), after)

    return draw


def _shifted(by: int) -> Callable[[np.random.Generator], Pair]:
    return lambda rng: Pair(known_field(), spot(7, (1, 1 + by), (2, 2), 0.55))


def _known_rise(rng: np.random.Generator) -> Pair:
    return Pair(known_field(), spot(7, (1, 1), (2, 2), 0.95))


def _worse(rng: np.random.Generator) -> Pair:
    return Pair(known_field(), known_field() + 0.15)


def _one_cell(rng: np.random.Generator) -> Pair:
    after = known_field()
    while True:
        r, c = (int(v) for v in rng.integers(0, 7, size=2))
        if after[r, c] == BASE:
            after[r, c] = BASE + 0.30
            return Pair(known_field(), after, watch=frozenset({(r, c)}))


NULL = "<= alpha"
CASES = (
    Case("same policy, other seed", NULL, _same),
    Case("same seed, coupling 0.5", NULL, _same, coupling=0.5),
    Case("same seed, coupling 0.9", NULL, _same, coupling=0.9),
    Case("spot 0.35 baseline may miss", NULL, _missed(0.35)),
    Case("spot 0.30 baseline may miss", NULL, _missed(0.30)),
    Case("cell rates vary, no pattern", NULL, _heterogeneous),
    Case("gradient 0.08-0.22", NULL, _gradient_pair),
    Case("K = 2", NULL, _same, k=2),
    Case("14 x 14, K = 10", NULL, _same_at(14), n=14, k=10),
    Case("12 cells missing, gradient", NULL, _missing_gradient),
    Case("6 cells missing in each", NULL, _missing_both),
    Case("known 2x2 shrank to 2x1", NULL, _shrunk),
    Case("new 2x2 +0.45", ">= 0.90", _new, null=False, expect="new"),
    Case("grown: adjacent 2x2 +0.45", ">= 0.90", _grown(0.45), null=False, expect="grew"),
    Case("grown: adjacent 2x2 +0.30", "(power)", _grown(0.30), null=False, expect="grew"),
    Case("grown: adjacent 2x1 +0.45", "(power)", _grown(0.45, (2, 1)), null=False, expect="grew"),
    Case("shifted by 1 cell", "(power)", _shifted(1), null=False, expect="moved"),
    Case("shifted by 2 cells", "(power)", _shifted(2), null=False, expect="moved"),
    Case("known 0.55 -> 0.95", ">= 0.80", _known_rise, null=False, expect="rise"),
    Case("worse everywhere +0.15", ">= 0.90", _worse, null=False, expect="global"),
)
CELL_CASES = (
    Case("one cell +0.30, paired c=1", "cell flagged >= 0.50", _one_cell, coupling=1.0),
    Case("one cell +0.30, paired c=0.5", "(sensitivity)", _one_cell, coupling=0.5),
    Case("one cell +0.30, independent", "(reference)", _one_cell),
)


def _labels(gate: Any) -> set[str]:
    """The statuses a verdict names, ``global`` for a global rise (old and new gates)."""
    labels = {region.status for region in gate.regions}
    if any("global FR rise" in reason for reason in gate.reasons):
        labels.add("global")
    return labels


def _correct(expect: str, labels: set[str]) -> bool:
    """Whether the verdict names what changed and nothing else."""
    changes = {"new", "grew", "moved to", "rise", "global"}
    if expect == "moved":
        named = labels & {"moved", "moved to", "grew"}
        return bool(named) and not labels & (changes - {"moved to", "grew"})
    return expect in labels and not labels & (changes - {expect})


def _missed_by(report: dict[str, Any], watch: frozenset[tuple[int, int]]) -> bool:
    windows = (report.get("scan") or {}).get("windows") or []
    for w in windows:
        cells = {
            (w["row"] + dr, w["col"] + dc) for dr in range(w["height"]) for dc in range(w["width"])
        }
        if cells & watch:
            return False
    return True


def run_case(
    case: Case, index: int, pairs: int, permutations: int, seed: int, rules: Sequence[str]
) -> dict[str, Any]:
    """Gate results of ``pairs`` simulated pairs of one case, per rule."""
    fails = {rule: 0 for rule in rules}
    correct = {rule: 0 for rule in rules}
    noted = {rule: 0 for rule in rules}
    missed = missed_fails = 0
    for pair_index in range(pairs):
        rng = np.random.default_rng([seed, index, pair_index])
        pair = case.draw(rng)
        before, after = run_pair(case, pair, pair_index, rng, permutations, tuple(rules))
        was_missed = bool(pair.watch) and _missed_by(before["significant"], pair.watch)
        missed += was_missed
        for rule in rules:
            gate = gate_against_baseline(
                RunSummary.from_report(after[rule], "candidate"),
                RunSummary.from_report(before[rule], "baseline"),
                ALPHA,
            )
            fails[rule] += not gate.passed
            noted[rule] += bool(getattr(gate, "notes", ()))
            correct[rule] += case.expect != "" and _correct(case.expect, _labels(gate))
            if rule == "significant" and was_missed:
                missed_fails += not gate.passed
    return {
        "fails": fails,
        "correct": correct,
        "noted": noted,
        "missed": missed,
        "missed_fails": missed_fails,
    }


def run_cell_case(case: Case, index: int, pairs: int, seed: int) -> dict[str, float]:
    """Per-cell compare: the changed cell flagged, any other cell flagged (family-wise)."""
    hit = false = 0
    tests: set[str] = set()
    for pair_index in range(pairs):
        rng = np.random.default_rng([seed, 100 + index, pair_index])
        pair = case.draw(rng)
        before, after = run_pair(case, pair, pair_index, rng, 0, ("significant",))
        changes = compare_cells(
            RunSummary.from_report(before["significant"], "baseline"),
            RunSummary.from_report(after["significant"], "candidate"),
            ALPHA,
        )
        flagged = {(c.row, c.col) for c in changes if c.regression}
        tests.update(c.test for c in changes)
        hit += bool(flagged & pair.watch)
        false += bool(flagged - pair.watch)
    return {"hit": hit / pairs, "false": false / pairs, "tests": "; ".join(sorted(tests))}


def _rate(count: int, total: int) -> str:
    if total == 0:
        return "    -      "
    p = count / total
    return f"{p:.3f}±{np.sqrt(max(p * (1 - p), 1e-12) / total):.3f}"


def _print_case(case: Case, result: dict[str, Any], pairs: int, rules: Sequence[str]) -> None:
    over = ""
    if case.null:
        worst = max(result["fails"].values()) / pairs
        se = np.sqrt(ALPHA * (1 - ALPHA) / pairs)
        over = "  OVER" if worst > ALPHA + 2 * se else ""
    cells = " ".join(f"{_rate(result['fails'][r], pairs):>12s}" for r in rules)
    print(f"{case.name:29s} {case.target:9s} {pairs:5d} {cells}   (gate fails){over}")
    if case.expect:
        cells = " ".join(f"{_rate(result['correct'][r], pairs):>12s}" for r in rules)
        print(f"{'':29s} {'':9s} {'':5s} {cells}   (names '{case.expect}' only)")
    if case.null and any(result["noted"].values()):
        cells = " ".join(f"{_rate(result['noted'][r], pairs):>12s}" for r in rules)
        print(f"{'':29s} {'':9s} {'':5s} {cells}   (notes a known spot fell)")
    if result["missed"]:
        print(
            f"{'':29s} {'':9s} {'':5s} baseline scan missed the spot in "
            f"{_rate(result['missed'], pairs)} of the pairs; gate fails among those "
            f"{_rate(result['missed_fails'], result['missed'])} (significant)"
        )


def main() -> None:
    """Run the cases and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=500, help="pairs per null case")
    parser.add_argument("--power-pairs", type=int, default=200, help="pairs per change case")
    parser.add_argument("--permutations", type=int, default=999)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cases", default="", help="comma-separated case indices (default all)")
    parser.add_argument("--cell-cases", action="store_true", help="also the per-cell compare")
    parser.add_argument("--rules", default=",".join(RULES))
    args = parser.parse_args()
    rules = args.rules.split(",")
    chosen = [int(i) for i in args.cases.split(",")] if args.cases else range(len(CASES))
    start, cpu = time.perf_counter(), time.process_time()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(
        f"gate calibration: alpha {ALPHA}, R = {args.permutations} for each run's scan; rate ± "
        f"binomial Monte Carlo SE; OVER = a null above alpha + 2 SE"
    )
    print(f"{'case':29s} {'target':9s} {'pairs':>5s} " + " ".join(f"{r:>12s}" for r in rules))
    for index in chosen:
        case = CASES[index]
        pairs = args.pairs if case.null else args.power_pairs
        case_cpu = time.process_time()
        result = run_case(case, index, pairs, args.permutations, args.seed, rules)
        _print_case(case, result, pairs, rules)
        print(f"{'':29s} {'':9s} {'':5s} CPU {time.process_time() - case_cpu:.0f} s", flush=True)
    if args.cell_cases:
        for index, case in enumerate(CELL_CASES):
            res = run_cell_case(case, index, args.power_pairs, args.seed)
            print(
                f"{case.name:29s} {case.target:22s} cell flagged {res['hit']:.3f}, family-wise "
                f"false alarm {res['false']:.3f} [{res['tests']}]"
            )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"wall {time.perf_counter() - start:.1f} s, CPU {time.process_time() - cpu:.1f} s, "
        f"peak RSS {peak:.0f} MiB"
    )


if __name__ == "__main__":
    main()
