"""Statistics v2 of the comparison: paired tests, BH, Tarone's family, contrasts, the gate.

References: scipy (binomtest), statsmodels (multipletests), brute-force enumeration; the
gate's calibration over many pairs is ``benchmarks/gate_calibration.py``.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.stats import binomtest

from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.gate import RunSummary, compare_cells, gate_against_baseline, pair_runs
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.stats.multiple_testing import (
    benjamini_hochberg,
    holm,
    holm_levels,
    tarone_family,
)
from pytest_pbs.core.stats.two_sample import (
    INDEPENDENT_CELL_TEST,
    PAIRED_CELL_TEST,
    independent_contrast_p,
    paired_contrast_p,
    sign_test_p,
)
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.report.json_report import report_dict

multitest = pytest.importorskip("statsmodels.stats.multitest")

GRID = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 7)


@pytest.mark.slow
def test_holm_and_bh_match_statsmodels() -> None:
    rng = np.random.default_rng(0)
    for _ in range(100):
        p = rng.uniform(0, 0.3, size=int(rng.integers(1, 15)))
        p[rng.random(p.size) < 0.2] = p[0]  # ties
        assert np.allclose(holm(list(p)), multitest.multipletests(p, method="holm")[1])
        assert np.allclose(
            benjamini_hochberg(list(p)), multitest.multipletests(p, method="fdr_bh")[1]
        )


def test_holm_levels_reject_what_holm_rejects() -> None:
    rng = np.random.default_rng(1)
    for _ in range(100):
        p = list(rng.uniform(0, 0.1, size=int(rng.integers(1, 6))))
        levels = holm_levels(p, 0.05)
        assert [lv is not None for lv in levels] == [q <= 0.05 for q in holm(p)]


def test_sign_test_is_scipys_one_sided_binomial_test() -> None:
    for worse, better in itertools.product(range(8), range(8)):
        if worse + better == 0:
            assert sign_test_p(0, 0) == 1.0
            continue
        expected = binomtest(worse, worse + better, 0.5, alternative="greater").pvalue
        assert sign_test_p(worse, better) == pytest.approx(expected, rel=1e-12)


def test_tarone_restriction_keeps_only_cells_that_can_reach_the_level() -> None:
    # min p 0.5^d of a sign test: d = 0 cells can never be significant.
    least = [1.0, 1.0, 0.5**6, 0.5**2, 0.5**9]
    family = tarone_family(least, 0.05)
    assert family == [False, False, True, False, True]
    assert tarone_family([1.0] * 4, 0.05) == [False] * 4


def _paired_brute(inside: list[int], outside: list[int]) -> float:
    """P(T >= t) by enumerating every way to choose the inside pairs (small cases)."""
    changes = inside + outside
    observed = sum(inside)
    hits = total = 0
    for chosen in itertools.combinations(range(len(changes)), len(inside)):
        total += 1
        hits += sum(changes[i] for i in chosen) >= observed
    return hits / total


def test_paired_contrast_matches_enumeration() -> None:
    rng = np.random.default_rng(2)
    for _ in range(30):
        inside = list(rng.choice([-1, 0, 1], size=int(rng.integers(1, 5)), p=[0.2, 0.5, 0.3]))
        outside = list(rng.choice([-1, 0, 1], size=int(rng.integers(1, 7)), p=[0.2, 0.6, 0.2]))
        p = paired_contrast_p(
            inside.count(1),
            inside.count(-1),
            len(inside),
            outside.count(1),
            outside.count(-1),
            len(outside),
        )
        assert p == pytest.approx(_paired_brute(inside, outside), abs=1e-12)


def test_independent_contrast_ignores_a_rise_everywhere() -> None:
    # Inside 0.55 -> 0.70 and outside 0.15 -> 0.30: the same rise, no contrast.
    assert independent_contrast_p(44, 80, 135, 900, 56, 80, 270, 900) > 0.3
    # Inside 0.55 -> 0.95 with the outside unchanged: a contrast.
    assert independent_contrast_p(44, 80, 135, 900, 76, 80, 135, 900) < 1e-6


def synthetic_run(
    field: np.ndarray, run_seed: int, noise: np.ndarray, select: str = "significant"
) -> dict:
    """Test double: K = 20 rollouts per cell of a 7x7 field, outcome = noise < field."""
    records = []
    for index in range(49 * 20):
        cell, k = divmod(index, 20)
        r, c = divmod(cell, 7)
        records.append(
            RolloutRecord(
                x=(c + 0.5) / 7,
                y=(r + 0.5) / 7,
                failed=bool(noise[index] < field[r, c]),
                seed=run_seed * 100_000 + index,
                cell=(r, c),
                k=k,
            )
        )
    return report_dict(analyze(records, GRID, select=select, seed=run_seed))


def _field() -> np.ndarray:
    field = np.full((7, 7), 0.15)
    field[1:3, 1:3] = 0.55
    return field


@pytest.mark.parametrize("select", ["top:7", "kneedle", "mixture"])
def test_noise_cells_of_other_rules_are_not_new_blind_spots(select: str) -> None:
    # Same policy, other seed: before the fix top:7 failed ~96% of such pairs.
    alarms = 0
    for pair in range(6):
        rng = np.random.default_rng([3, pair])
        base = synthetic_run(_field(), 2 * pair + 1, rng.random(980), select)
        now = synthetic_run(_field(), 2 * pair + 2, rng.random(980), select)
        gate = gate_against_baseline(
            RunSummary.from_report(now, "now"), RunSummary.from_report(base, "base")
        )
        alarms += not gate.passed
        assert not any(s.status == "new" for s in gate.regions) or not gate.passed
    assert alarms <= 1


def test_new_blind_spot_outside_the_known_cells_is_found_under_top7() -> None:
    rng = np.random.default_rng(4)
    base = synthetic_run(_field(), 1, rng.random(980), "top:7")
    field = _field()
    field[4:6, 4:6] = 0.6
    now = synthetic_run(field, 2, rng.random(980), "top:7")
    gate = gate_against_baseline(
        RunSummary.from_report(now, "now"), RunSummary.from_report(base, "b")
    )
    new = [s for s in gate.regions if s.status == "new"]
    assert new and {(4, 4), (5, 5)} <= set().union(*[set(s.cells) for s in new])
    assert any(reason.startswith("new blind spot") for reason in gate.reasons)


def test_worse_everywhere_is_a_global_rise_not_a_region_rise() -> None:
    rng = np.random.default_rng(5)
    base = synthetic_run(_field(), 1, rng.random(980))
    now = synthetic_run(_field() + 0.15, 2, rng.random(980))
    gate = gate_against_baseline(
        RunSummary.from_report(now, "now"), RunSummary.from_report(base, "b")
    )
    assert not any(s.status == "rise" for s in gate.regions)
    assert gate.global_change is not None and gate.global_change.p_adjusted <= 0.05
    assert any("global FR rise" in reason for reason in gate.reasons)


def test_same_run_seed_pairs_the_runs_and_says_so() -> None:
    rng = np.random.default_rng(6)
    noise = rng.random(980)
    base = synthetic_run(_field(), 7, noise)
    field = _field()
    field[5, 5] = 0.45
    now = synthetic_run(field, 7, noise)  # same seed, same noise: a deterministic simulator
    before, after = RunSummary.from_report(base, "b"), RunSummary.from_report(now, "a")
    pairing = pair_runs(before, after)
    assert pairing is not None and int(pairing.pairs.sum()) == 980
    assert int(pairing.better.sum()) == 0 and int(pairing.worse.sum()) == int(pairing.worse[5, 5])
    changes = compare_cells(before, after)
    assert {c.test for c in changes} == {PAIRED_CELL_TEST}
    flagged = [(c.row, c.col) for c in changes if c.regression]
    assert flagged == ([(5, 5)] if pairing.worse[5, 5] >= 5 else [])
    assert sum(c.testable for c in changes) == 1
    # Another run seed: independent samples.
    other = RunSummary.from_report(synthetic_run(field, 8, rng.random(980)), "c")
    assert pair_runs(before, other) is None
    assert {c.test for c in compare_cells(before, other)} == {INDEPENDENT_CELL_TEST}


def test_bh_flags_at_least_what_holm_flags() -> None:
    rng = np.random.default_rng(9)
    base = synthetic_run(np.full((7, 7), 0.15), 1, rng.random(980))
    field = np.full((7, 7), 0.15)
    field[0, :4] = 0.6
    now = synthetic_run(field, 2, rng.random(980))
    before, after = RunSummary.from_report(base, "b"), RunSummary.from_report(now, "a")
    holm_cells = {(c.row, c.col) for c in compare_cells(before, after) if c.regression}
    bh_cells = {
        (c.row, c.col) for c in compare_cells(before, after, correction="bh") if c.regression
    }
    assert holm_cells <= bh_cells and bh_cells
    assert math.isclose(sum(1 for _ in bh_cells), len(bh_cells))
