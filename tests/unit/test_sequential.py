"""The group-sequential scan of ``--pbs-early-stop`` (core/stats/sequential.py)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.stats import norm

from pytest_pbs.core.stats.selection import critical_index, permutation_maxima, window_llrs
from pytest_pbs.core.stats.sequential import (
    SequentialDesign,
    _stage_rng,
    alpha_spent,
    batch_maxima,
    sequential_looks,
    stage_bounds,
)


def _stages(rates: np.ndarray, bounds, rng) -> list[tuple[np.ndarray, np.ndarray]]:
    """Test double: per-stage counts and Bernoulli failures of a synthetic rate grid."""
    out = []
    for start, end in bounds:
        counts = np.full(rates.shape, end - start, dtype=np.int64)
        out.append((counts, rng.binomial(counts, rates).astype(np.int64)))
    return out


def test_spending_functions_match_their_formulas() -> None:
    alpha = 0.05
    for t in (0.2, 0.5, 0.8):
        assert alpha_spent(t, alpha, "pocock") == pytest.approx(
            alpha * math.log(1 + (math.e - 1) * t)
        )
        z = norm.ppf(1 - alpha / 2)
        assert alpha_spent(t, alpha, "obf") == pytest.approx(2 - 2 * norm.cdf(z / math.sqrt(t)))
    for kind in ("pocock", "obf"):
        values = [alpha_spent(t, alpha, kind) for t in np.linspace(0, 1, 11)]
        assert values[0] == 0 and values[-1] == alpha
        assert all(a <= b for a, b in itertools.pairwise(values))
    with pytest.raises(ValueError, match="unknown spending"):
        alpha_spent(0.5, alpha, "linear")


def test_stage_bounds_cover_every_rollout_once() -> None:
    assert stage_bounds(20, 5) == [(0, 4), (4, 8), (8, 12), (12, 16), (16, 20)]
    assert stage_bounds(10, 4) == [(0, 3), (3, 5), (5, 8), (8, 10)]
    assert stage_bounds(3, 5) == [(0, 1), (1, 2), (2, 3)]  # empty stages dropped


def test_batch_maxima_equals_the_scan_window_by_window() -> None:
    rng = np.random.default_rng(3)
    counts = rng.integers(1, 6, (5, 5))
    maps = np.stack([rng.binomial(counts, 0.3) for _ in range(6)])
    expected = [window_llrs(counts, m, 3)[1].max() for m in maps]
    np.testing.assert_allclose(batch_maxima(maps, counts, 3), expected, rtol=1e-12)


def test_one_stage_is_the_fixed_sample_scan() -> None:
    """J = 1: the rejection boundary is the permutation scan's critical LLR (same draws)."""
    rng = np.random.default_rng(0)
    counts = np.full((6, 6), 8, dtype=np.int64)
    failures = rng.binomial(counts, 0.2).astype(np.int64)
    design = SequentialDesign(stages=1, k=8, alpha=0.05, permutations=199)
    (look,) = sequential_looks([(counts, failures)], design, seed=11)
    maxima = permutation_maxima(counts, failures, 3, 199, _stage_rng(11, 1))
    index = critical_index(199, 0.05)
    assert index is not None
    assert look.reject_boundary == pytest.approx(maxima[index])
    assert look.decision == ("fail" if look.statistic > maxima[index] else "pass")


def test_later_looks_extend_earlier_ones() -> None:
    """Looks of stages 1..j are a prefix of those of 1..j+1 (the controller recomputes)."""
    rng = np.random.default_rng(5)
    design = SequentialDesign(stages=4, k=12, alpha=0.05, permutations=99)
    stages = _stages(np.full((5, 5), 0.2), design.bounds, rng)
    full = sequential_looks(stages, design, seed=2)
    for j in range(1, len(full)):
        assert sequential_looks(stages[:j], design, seed=2) == full[:j]


def test_a_policy_that_never_fails_passes_early() -> None:
    """No failure at all: stage 1 (4 per cell) is not enough against a 2x2 +0.25 blind spot
    (a path of it shows no failure in about 1% of cases, above the beta spent by then), stage
    2 is."""
    design = SequentialDesign(stages=5, k=20, alpha=0.05, permutations=199)
    zeros = [(np.full((7, 7), 4, dtype=np.int64), np.zeros((7, 7), dtype=np.int64))] * 5
    looks = sequential_looks(zeros, design, seed=0)
    assert [look.decision for look in looks] == ["continue", "pass"]
    assert looks[1].accept_boundary > 0 == looks[1].statistic


def test_a_strong_blind_spot_fails_early() -> None:
    rates = np.full((7, 7), 0.05)
    rates[2:4, 2:4] = 0.9
    design = SequentialDesign(stages=5, k=20, alpha=0.05, permutations=199)
    looks = sequential_looks(_stages(rates, design.bounds, np.random.default_rng(1)), design, 0)
    assert looks[-1].decision == "fail" and looks[-1].stage <= 2


@pytest.mark.slow
def test_false_alarms_stay_at_alpha_by_simulation() -> None:
    """Flat fields (test double): early-stop false alarms <= alpha + 3 standard errors."""
    alpha, runs = 0.1, 300
    design = SequentialDesign(stages=3, k=9, alpha=alpha, permutations=99, alternatives=100)
    rng = np.random.default_rng(7)
    fails = 0
    for run in range(runs):
        stages = _stages(np.full((5, 5), 0.2), design.bounds, rng)
        fails += sequential_looks(stages, design, seed=run)[-1].decision == "fail"
    assert fails / runs <= alpha + 3 * math.sqrt(alpha * (1 - alpha) / runs)
