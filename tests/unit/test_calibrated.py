"""The calibrated early acceptance (core/stats/calibrated.py) against independent references.

scipy's noncentral hypergeometric law for each stage's law given the total, a loop over the
windows for the statistic, and simulation for the pass rate it promises: a blind spot of the
family at its least favourable rate (``p = (1 - delta) / 2``, where the Bernoulli field given
the totals is exactly the simulated law) and off it passes early at most ``beta`` + 2 SE.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import hypergeom, nchypergeom_fisher

from pytest_pbs.core.stats.acceptance import logit_rise
from pytest_pbs.core.stats.calibrated import (
    Family,
    calibrated_acceptance,
    draw_stage,
    is_below,
    shape_values,
    stage_law,
    window_members,
)
from pytest_pbs.core.stats.sequential import SequentialDesign, sequential_looks, stage_bounds


def _unequal_counts() -> np.ndarray:
    counts = np.random.default_rng(4).integers(1, 4, (4, 4))
    counts[0, 0] = 0
    return counts


def test_stage_law_equals_scipy_noncentral_hypergeometric() -> None:
    counts, total, side, lam = _unequal_counts(), 9, 2, 1.3
    law = stage_law(counts, total, side, lam)
    big = int(counts.sum())
    v = 0
    for r in range(3):
        for c in range(3):
            inside = int(counts[r : r + side, c : c + side].sum())
            x = np.arange(law.cdf.shape[1])
            assert law.n_in[v] == inside
            ref = nchypergeom_fisher(big, inside, total, math.exp(lam))
            np.testing.assert_allclose(law.cdf[v], ref.cdf(x), atol=1e-9)
            assert law.mean[v] == pytest.approx(ref.mean(), abs=1e-9)
            support = x[x <= inside]
            flat = hypergeom.logpmf(support, big, inside, total)
            assert law.log_a[v] == pytest.approx(logsumexp(flat + lam * support), abs=1e-9)
            v += 1


def test_draw_stage_follows_the_conditional_law() -> None:
    """The window's failures follow the tilted law, the stage total is kept, no cell fails
    more often than it ran, and the rest of the total falls uniformly on the other rollouts."""
    counts, total, side, lam = _unequal_counts(), 7, 2, 1.0
    law = stage_law(counts, total, side, lam)
    members = window_members(4, side)
    window, m = 4, 40_000  # the centre window
    draws = draw_stage(counts, total, np.full(m, window), law, members, np.random.default_rng(0))
    assert (draws.sum(axis=(1, 2)) == total).all()
    assert (draws <= counts[None]).all()
    inside = members[window].reshape(4, 4)
    hits = draws[:, inside].sum(axis=1)
    pmf = np.diff(np.concatenate([[0.0], law.cdf[window]]))
    seen = np.bincount(hits, minlength=pmf.size) / m
    np.testing.assert_allclose(seen, pmf, atol=4 * math.sqrt(0.25 / m))
    outside = ~inside & (counts > 0)
    per_rollout = draws.mean(axis=0)[outside] / counts[outside]
    expected = (total - law.mean[window]) / counts[~inside].sum()
    np.testing.assert_allclose(per_rollout, expected, rtol=0.05)


def test_shape_values_equal_the_brute_force_mixture() -> None:
    rng = np.random.default_rng(2)
    n, side, lam = 5, 2, logit_rise(0.3)
    failures = rng.integers(0, 4, (6, n, n))
    windows = (n - side + 1) ** 2
    log_a, mean = rng.normal(3.0, 1.0, windows), rng.uniform(2.0, 9.0, windows)
    got = shape_values(failures, side, lam, log_a, mean)
    for m in range(failures.shape[0]):
        sums = np.array(
            [
                failures[m, r : r + side, c : c + side].sum()
                for r in range(n - side + 1)
                for c in range(n - side + 1)
            ]
        )
        if (sums > mean + 1e-9).any():
            assert got[m] == np.inf
        else:
            assert got[m] == pytest.approx(math.log(np.mean(np.exp(lam * sums - log_a))))


def test_family_values_mix_the_shapes() -> None:
    family = Family.start(4, [(1, 0.5), (2, 0.3)])
    counts = np.full((4, 4), 2, dtype=np.int64)
    family.add_stage(counts, 6)
    failures = np.zeros((1, 4, 4), dtype=np.int64)
    failures[0, 0, :3] = 2
    each = [
        shape_values(failures, s, lam, a, m)[0]
        for s, lam, a, m in zip(family.sides, family.rises, family.log_a, family.mean, strict=True)
    ]
    expected = math.log(np.mean(np.exp(each))) if np.isfinite(each).all() else math.inf
    assert family.values(failures)[0] == pytest.approx(expected)
    assert is_below(1.0, math.inf) and not is_below(math.inf, math.inf)
    assert not is_below(1.0, 1.0) and not is_below(0.0, -math.inf)


def _early_passes(n, k, stages, base, side, delta, shapes, beta, paths, runs, seed) -> float:
    """Share of synthetic fields (test double) with one ``side x side`` ``+delta`` spot at a
    uniform position that the calibrated acceptance passes before the last look."""
    rng = np.random.default_rng(seed)
    bounds = stage_bounds(k, stages)
    counts = [np.full((n, n), b - a, dtype=np.int64) for a, b in bounds[:-1]]
    passed = 0
    for run in range(runs):
        rates = np.full((n, n), base)
        row, col = rng.integers(0, n - side + 1, 2)
        rates[row : row + side, col : col + side] = min(1.0, base + delta)
        failures = [rng.binomial(c, rates) for c in counts]
        values, cuts = calibrated_acceptance(counts, failures, shapes, beta, paths, run, counts)
        passed += any(is_below(v, b) for v, b in zip(values, cuts, strict=True))
    return passed / runs


@pytest.mark.slow
@pytest.mark.parametrize(
    ("n", "k", "base", "side", "delta"),
    [(3, 10, 0.25, 1, 0.5), (4, 12, 0.35, 2, 0.3), (3, 10, 0.65, 1, 0.3), (5, 20, 0.1, 2, 0.3)],
)
def test_a_family_spot_passes_early_at_most_beta(
    n: int, k: int, base: float, side: int, delta: float
) -> None:
    """The first two cases sit at the least favourable rate ``(1 - delta) / 2`` (the bound is
    exact there but for ties); the others are off it (the tilting argument)."""
    beta, runs = 0.1, 300
    shapes = [(1, 0.5), (2, 0.3)] if side == 2 else [(1, delta)]
    share = _early_passes(n, k, 5, base, side, delta, shapes, beta, 99, runs, [n, k, side])
    assert share <= beta + 2 * math.sqrt(beta * (1 - beta) / runs)


@pytest.mark.slow
def test_the_calibrated_default_passes_flat_fields_early_and_spots_rarely() -> None:
    """Through ``sequential_looks`` (rejection off: R = 9 allows none at alpha 0.05): the
    default acceptance passes flat fields early most of the time and 1x1 +0.5 spots at most
    beta + 2 SE of the time, at the same rate."""
    design = SequentialDesign(stages=5, k=12, alpha=0.05, permutations=9, beta=0.1)
    assert design.acceptance == "calibrated"
    runs, n, base = 200, 4, 0.25
    rng = np.random.default_rng(9)
    early = {0.0: 0, 0.5: 0}
    for lift in early:
        for run in range(runs):
            rates = np.full((n, n), base)
            rates[tuple(rng.integers(0, n, 2))] += lift
            stages = [
                (np.full((n, n), b - a), rng.binomial(b - a, rates)) for a, b in design.bounds
            ]
            looks = sequential_looks(stages, design, seed=run)
            early[lift] += looks[-1].decision == "pass" and looks[-1].stage < 5
    assert early[0.5] / runs <= 0.1 + 2 * math.sqrt(0.1 * 0.9 / runs)
    assert early[0.0] / runs > 0.3
