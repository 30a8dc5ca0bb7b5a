"""The ``mixture`` selection (adaptive size) on synthetic per-cell counts."""

from __future__ import annotations

import numpy as np
import pytest

from pytest_pbs.core.search.mixture import fit_mixture, max_set_llr, select_mixture
from pytest_pbs.core.stats.llr import set_llr


def synthetic_counts(rates: np.ndarray, k: int, rng: np.random.Generator):
    """Test double: k Bernoulli rollouts per cell at the given rates."""
    counts = np.full(rates.shape, k)
    return counts, rng.binomial(k, rates)


@pytest.mark.parametrize(
    "cells", [[(6, 6)], [(2, 2), (2, 3), (3, 2), (3, 3)], [(4, c) for c in range(7)]]
)
def test_planted_blind_spot_is_selected_with_its_size(cells: list[tuple[int, int]]) -> None:
    rates = np.full((7, 7), 0.15)
    for cell in cells:
        rates[cell] = 0.75
    hits = 0
    for seed in range(20):
        counts, failures = synthetic_counts(rates, 20, np.random.default_rng(seed))
        result = select_mixture(counts, failures, rng=np.random.default_rng(seed))
        hits += set(map(tuple, np.argwhere(result.selected).tolist())) == set(cells)
    assert hits >= 16


@pytest.mark.slow
def test_flat_field_rarely_selects_anything() -> None:
    rates = np.full((7, 7), 0.2)
    alarms = 0
    for seed in range(60):
        counts, failures = synthetic_counts(rates, 20, np.random.default_rng(seed))
        alarms += select_mixture(counts, failures, rng=np.random.default_rng(seed)).selected.any()
    assert alarms <= 8  # alpha = 0.05: about 3 of 60 expected


def test_fit_recovers_rates() -> None:
    rates = np.full((7, 7), 0.1)
    rates[:2, :] = 0.7
    counts, failures = synthetic_counts(rates, 200, np.random.default_rng(0))
    fit = fit_mixture(counts, failures)
    assert fit is not None
    assert fit.p0 == pytest.approx(0.1, abs=0.02)
    assert fit.p1 == pytest.approx(0.7, abs=0.03)
    assert fit.weight == pytest.approx(14 / 49, abs=0.01)
    assert ((fit.posterior > 0.5) == (rates > 0.5)).all()


def test_nothing_to_fit() -> None:
    counts = np.full((3, 3), 10)
    assert fit_mixture(counts, np.zeros((3, 3), dtype=int)) is None
    assert fit_mixture(counts, counts) is None
    assert not select_mixture(
        np.zeros((3, 3), dtype=int), np.zeros((3, 3), dtype=int)
    ).selected.any()


def test_max_set_llr_is_the_maximum_over_all_sets() -> None:
    rng = np.random.default_rng(3)
    counts = rng.integers(1, 15, size=(2, 3))
    failures = rng.binomial(counts, 0.4)
    best = 0.0
    for bits in range(1, 2**6):
        mask = np.array([(bits >> i) & 1 for i in range(6)], dtype=bool).reshape(2, 3)
        best = max(best, set_llr(mask, failures, counts))
    maxima, _ = max_set_llr(counts.ravel(), failures.ravel())
    assert maxima[0] == pytest.approx(best, rel=1e-12, abs=1e-12)


def test_same_rng_same_selection() -> None:
    rates = np.full((7, 7), 0.15)
    rates[3, 3] = 0.5
    counts, failures = synthetic_counts(rates, 20, np.random.default_rng(1))
    a = select_mixture(counts, failures, rng=np.random.default_rng(5))
    b = select_mixture(counts, failures, rng=np.random.default_rng(5))
    assert (a.selected == b.selected).all() and a.p_value == b.p_value


def test_mixture_keeps_only_cells_inside_accepted_windows_and_needs_a_gap() -> None:
    from pytest_pbs.core.search.mixture import MIN_GAP, mixture_selection
    from pytest_pbs.core.stats.selection import scan_counts

    counts = np.full((7, 7), 20)
    failures = np.full((7, 7), 3)
    failures[1:3, 1:3] = 16  # a blind spot the scan accepts
    failures[5, 5] = 9  # a noisy cell the mixture might like, but no accepted window holds it
    scan = scan_counts(counts, failures, permutations=199, rng=np.random.default_rng(0))
    selected, note = mixture_selection(counts, failures, scan)
    assert note is None
    assert selected[1:3, 1:3].all()
    assert not (selected & ~scan.selected).any()
    # Two rates closer than MIN_GAP are one class: nothing selected, and the note says why.
    close = np.full((7, 7), 4)
    close[0, 0] = 6
    gate = scan_counts(counts, failures, permutations=199, rng=np.random.default_rng(0))
    chosen, why = mixture_selection(counts, close, gate)
    fit = fit_mixture(counts, close)
    if fit is not None and fit.p1 - fit.p0 < MIN_GAP:
        assert not chosen.any() and why is not None and "differ by less than" in why


def test_em_reports_convergence() -> None:
    counts = np.full((5, 5), 30)
    failures = np.full((5, 5), 5)
    failures[0, :2] = 25
    fit = fit_mixture(counts, failures)
    assert fit is not None and fit.converged and 0 < fit.iterations < 500
