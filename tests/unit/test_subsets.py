"""The subset scan (exact by LTSS, against brute force) and the delta-region rule."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from pytest_pbs.core.stats.llr import scan_llr
from pytest_pbs.core.stats.margin import margin_selection, shrunk_rates
from pytest_pbs.core.stats.subsets import best_subsets, neighbourhoods, subset_scan


def _brute_best(counts: np.ndarray, failures: np.ndarray, hoods: list[tuple[int, ...]]) -> float:
    best = 0.0
    for hood in hoods:
        for size in range(1, len(hood) + 1):
            for subset in itertools.combinations(hood, size):
                cells = list(subset)
                value = float(
                    scan_llr(
                        failures[cells].sum(), counts[cells].sum(), failures.sum(), counts.sum()
                    )
                )
                best = max(best, value)
    return best


@pytest.mark.parametrize("seed", range(12))
def test_ltss_finds_the_best_subset_of_every_neighbourhood(seed: int) -> None:
    """All 2^k subsets of each neighbourhood against the k prefixes by rate (Neill's LTSS),
    with unequal counts and empty cells."""
    rng = np.random.default_rng(seed)
    n = 4
    counts = rng.integers(0, 7, n * n)
    failures = rng.binomial(counts, rng.uniform(0.0, 0.9, n * n))
    groups = neighbourhoods(n, (1.0, 1.5))
    hoods = [tuple(int(i) for i in row) for group in groups for row in group]
    best, subsets = best_subsets(counts, failures[None], groups)
    assert best[0] == pytest.approx(_brute_best(counts, failures, hoods), rel=1e-10, abs=1e-12)
    chosen = subsets[0]
    if best[0] > 0:
        value = scan_llr(failures[chosen].sum(), counts[chosen].sum(), failures.sum(), counts.sum())
        assert float(value) == pytest.approx(best[0], rel=1e-10)


def test_neighbourhoods_are_disks_without_duplicates() -> None:
    groups = neighbourhoods(5, (1.0, 1.5))
    hoods = [tuple(row) for group in groups for row in group]
    assert len(hoods) == len(set(hoods))
    centre = 2 * 5 + 2
    assert (centre - 5, centre - 1, centre, centre + 1, centre + 5) in hoods
    assert any(len(h) == 9 and centre in h for h in hoods)


def test_an_l_shaped_blind_spot_is_found_whole() -> None:
    counts = np.full((7, 7), 20)
    rates = np.full((7, 7), 0.1)
    rates[4, 1:5] = rates[1:5, 1] = 0.7  # an L the 3 x 3 windows cannot hold
    failures = np.random.default_rng(2).binomial(counts, rates)
    result = subset_scan(
        counts, failures, permutations=199, alpha=0.05, rng=np.random.default_rng(3)
    )
    assert result.p_value <= 0.01
    truth = rates > 0.5
    assert (result.selected & truth).sum() >= 6 and (result.selected & ~truth).sum() <= 2


@pytest.mark.slow
@pytest.mark.parametrize(("n", "base", "k"), [(5, 0.5, 4), (7, 0.05, 10), (4, 0.3, 2)])
def test_subset_scan_false_alarms_at_most_alpha(n: int, base: float, k: int) -> None:
    """Flat fields with unequal counts and empty cells: P(p <= 0.05) <= 0.05 + 2 SE."""
    rng = np.random.default_rng([4, n, k])
    runs, hits = 300, 0
    for _ in range(runs):
        counts = rng.integers(0, 2 * k + 1, (n, n))
        failures = rng.binomial(counts, base)
        hits += subset_scan(counts, failures, permutations=39, alpha=0.05, rng=rng).p_value <= 0.05
    assert hits / runs <= 0.05 + 2 * math.sqrt(0.05 * 0.95 / runs)


def test_shrunk_rates_against_a_loop() -> None:
    rng = np.random.default_rng(5)
    counts = rng.integers(0, 6, (4, 5))
    failures = rng.binomial(counts, 0.4)
    got = shrunk_rates(counts, failures)
    overall = failures.sum() / counts.sum()
    for r in range(4):
        for c in range(5):
            near = [
                (r + dr, c + dc)
                for dr in (-1, 0, 1)
                for dc in (-1, 0, 1)
                if (dr or dc) and 0 <= r + dr < 4 and 0 <= c + dc < 5
            ]
            n_near = sum(counts[x] for x in near)
            local = sum(failures[x] for x in near) / n_near if n_near else overall
            if counts[r, c] == 0:
                assert math.isnan(got[r, c])
            else:
                want = (failures[r, c] + 4 * local) / (counts[r, c] + 4)
                assert got[r, c] == pytest.approx(want)


def test_margin_selects_the_region_above_the_margin_and_nothing_ungated() -> None:
    counts = np.full((7, 7), 40)
    rates = np.full((7, 7), 0.1)
    rates[2:5, 2:5] = 0.8
    failures = np.random.default_rng(6).binomial(counts, rates)
    chosen = margin_selection(counts, failures, 0.2)
    assert (chosen == (rates > 0.5)).mean() >= 47 / 49
    assert not margin_selection(counts, failures, 0.2, gate=False).any()
    assert not margin_selection(counts, failures, 0.9).any()  # above every cell
