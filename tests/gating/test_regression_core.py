"""Run comparison: Holm against a brute-force reference, Fisher from scipy, the baseline gate."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.stats import fisher_exact

from pytest_pbs.core.gate import FailExpression, RunSummary, compare_cells, gate_against_baseline
from pytest_pbs.core.stats.multiple_testing import holm
from pytest_pbs.core.stats.two_sample import rise_p_value
from pytest_pbs.errors import PbsInputError


def _holm_reference(p: list[float]) -> list[float]:
    """Holm's adjusted p-values from the definition: max over the step-down prefix."""
    m = len(p)
    order = np.argsort(p, kind="stable")
    adjusted = np.empty(m)
    for rank, index in enumerate(order):
        adjusted[index] = min(1.0, max((m - j) * p[order[j]] for j in range(rank + 1)))
    return list(adjusted)


def test_holm_matches_the_definition() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        p = list(rng.uniform(0, 0.2, size=int(rng.integers(1, 12))))
        assert np.allclose(holm(p), _holm_reference(p))


def test_rise_p_value_is_scipys_one_sided_fisher_or_its_mid_p() -> None:
    for fb, nb, fa, na in itertools.product([0, 3, 10], [10, 20], [0, 5, 12], [12, 20]):
        if fb > nb or fa > na:
            continue
        expected = fisher_exact([[fa, na - fa], [fb, nb - fb]], alternative="greater").pvalue
        assert rise_p_value(fb, nb, fa, na, mid_p=False) == pytest.approx(expected)
        # mid-p by enumeration of the hypergeometric law of the failures after.
        total, failed = nb + na, fb + fa

        def prob(x: int, failed: int = failed, total: int = total, na: int = na) -> float:
            return math.comb(failed, x) * math.comb(total - failed, na - x) / math.comb(total, na)

        top = min(failed, na)
        mid = sum(prob(x) for x in range(fa + 1, top + 1)) + 0.5 * prob(fa)
        assert rise_p_value(fb, nb, fa, na) == pytest.approx(mid, abs=1e-12)
    assert rise_p_value(0, 0, 3, 5) == 1.0


def _summary(
    failures: np.ndarray,
    n: int = 20,
    regions: list[list[tuple[int, int]]] | None = None,
    scan_p: float | None = 0.001,
    grid: int = 4,
    workspace: tuple = (0, 1, 0, 1),
) -> dict:
    return {
        "grid": grid,
        "workspace": list(workspace),
        "fr": float(failures.sum() / (n * grid * grid)),
        "region_llr": 10.0 if regions else 0.0,
        "scan_p": scan_p,
        "cells": [
            {"row": r, "col": c, "n": n, "failures": int(failures[r, c])}
            for r in range(grid)
            for c in range(grid)
        ],
        "regions": [
            {"cells": [list(rc) for rc in cells], "bounds": [0, 0.25, 0, 0.25]}
            for cells in (regions or [])
        ],
    }


def test_new_region_fails_and_known_region_passes() -> None:
    flat = np.full((4, 4), 3)
    hot = flat.copy()
    hot[2:4, 2:4] = 15
    baseline_flat = RunSummary.from_report(_summary(flat), "flat.json")
    current = RunSummary.from_report(
        _summary(hot, regions=[[(2, 2), (2, 3), (3, 2), (3, 3)]]), "now"
    )
    gate = gate_against_baseline(current, baseline_flat)
    assert not gate.passed
    assert [r.status for r in gate.regions] == ["new"]
    assert "new blind spot" in gate.reasons[0] and "r2c2" in gate.reasons[0]

    baseline_hot = RunSummary.from_report(_summary(hot, regions=[[(2, 2), (3, 3)]]), "earlier.json")
    gate = gate_against_baseline(current, baseline_hot)
    assert gate.passed, gate.reasons
    assert [r.status for r in gate.regions] == ["known", "known"]  # two known blind spots


def test_a_significant_rise_inside_a_known_region_fails() -> None:
    before = np.full((4, 4), 3)
    before[0, 0] = 8
    after = before.copy()
    after[0, 0] = 19
    region = [[(0, 0)]]
    gate = gate_against_baseline(
        RunSummary.from_report(_summary(after, regions=region), "now"),
        RunSummary.from_report(_summary(before, regions=region), "base"),
    )
    assert [r.status for r in gate.regions] == ["rise"]
    assert not gate.passed


def test_regions_of_an_insignificant_scan_are_not_new() -> None:
    flat = np.full((4, 4), 3)
    current = RunSummary.from_report(_summary(flat, regions=[[(1, 1)]], scan_p=0.4), "now")
    assert gate_against_baseline(current, RunSummary.from_report(_summary(flat), "b")).passed


@pytest.mark.parametrize(
    ("change", "message"),
    [({"grid": 5}, "grid"), ({"workspace": [0, 2, 0, 1]}, "workspace")],
)
def test_incompatible_baselines_are_named(change: dict, message: str) -> None:
    flat = np.full((4, 4), 3)
    other = _summary(np.full((5, 5), 3), grid=5) if "grid" in change else _summary(flat)
    other.update({k: v for k, v in change.items() if k != "grid"})
    with pytest.raises(PbsInputError, match=f"baseline old.json.*{message}"):
        gate_against_baseline(
            RunSummary.from_report(_summary(flat), "now"), RunSummary.from_report(other, "old.json")
        )


def test_corrupt_report_is_named() -> None:
    with pytest.raises(PbsInputError, match=r"bad\.json: not a pytest-pbs report"):
        RunSummary.from_report({"grid": 3}, "bad.json")


@pytest.mark.slow
def test_identical_policies_rarely_flag_a_cell_regression() -> None:
    # Test double: two runs of the same synthetic policy (flat p = 0.2) with different seeds.
    rng = np.random.default_rng(7)
    alarms = 0
    runs = 200
    for _ in range(runs):
        a, b = rng.binomial(20, 0.2, size=(2, 7, 7))
        changes = compare_cells(
            RunSummary.from_report(_summary(a, grid=7), "a"),
            RunSummary.from_report(_summary(b, grid=7), "b"),
        )
        alarms += any(c.regression for c in changes)
    assert alarms / runs <= 0.05


def test_a_real_regression_is_flagged() -> None:
    rng = np.random.default_rng(8)
    a = rng.binomial(20, 0.15, size=(7, 7))
    b = rng.binomial(20, 0.15, size=(7, 7))
    b[3, 3] = 18
    changes = compare_cells(
        RunSummary.from_report(_summary(a, grid=7), "a"),
        RunSummary.from_report(_summary(b, grid=7), "b"),
    )
    assert [(c.row, c.col) for c in changes if c.regression] == [(3, 3)]


def test_fail_expressions() -> None:
    absolute = FailExpression.parse("fr:+0.05")
    assert absolute.fails({"fr": 0.10}, {"fr": 0.14}) is None
    assert "fr rose from 0.1 to 0.16" in (absolute.fails({"fr": 0.10}, {"fr": 0.16}) or "")
    relative = FailExpression.parse("region_llr:+20%")
    assert relative.fails({"region_llr": 10.0}, {"region_llr": 11.9}) is None
    assert relative.fails({"region_llr": 10.0}, {"region_llr": 12.5}) is not None
    with pytest.raises(PbsInputError, match="invalid expression 'fr>3' from --pbs-compare-fail"):
        FailExpression.parse("fr>3")


def test_the_old_module_path_resolves_to_the_new_objects() -> None:
    import pytest_pbs.core.gate as gate
    import pytest_pbs.core.regression as old
    import pytest_pbs.core.stats.multiple_testing as multiple_testing
    import pytest_pbs.core.stats.two_sample as two_sample

    for name in old.__all__:
        home = next(
            (m for m in (gate, multiple_testing, two_sample) if hasattr(m, name)),
            None,
        )
        if home is None:
            from pytest_pbs.core.gate import runs

            home = runs
        assert getattr(old, name) is getattr(home, name), name
