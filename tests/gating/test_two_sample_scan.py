"""The gate's two-sample statistics against independent references: scipy's Fisher exact and
hypergeometric law, statsmodels' Mantel-Haenszel test, brute-force enumeration of the
conditional laws."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.stats import binom, fisher_exact, hypergeom

from pytest_pbs.core.stats.rise_scan import (
    contrast_z,
    independent_scores,
    paired_scores,
    permutations_for,
    rise_scan,
    set_contrast_p,
)
from pytest_pbs.core.stats.two_sample import discordant_contrast_p, stratified_rise_p

contingency = pytest.importorskip("statsmodels.stats.contingency_tables")


def test_discordant_contrast_is_fishers_one_sided_test() -> None:
    for wi, bi, wo, bo in itertools.product(range(5), range(5), range(0, 9, 2), range(0, 9, 3)):
        if wi + bi == 0 or wo + bo == 0:
            assert discordant_contrast_p(wi, bi, wo, bo) == 1.0
            continue
        expected = fisher_exact([[wi, bi], [wo, bo]], alternative="greater").pvalue
        assert discordant_contrast_p(wi, bi, wo, bo) == pytest.approx(expected, rel=1e-9)


def _stratified_brute(nb, cb, na, ca, fall=False) -> float:
    """P(T >= t) by enumerating every combination of the strata's hypergeometric outcomes."""
    supports, laws = [], []
    for n0, c0, n1, c1 in zip(nb, cb, na, ca, strict=True):
        if n0 == 0 or n1 == 0:
            continue
        m = c0 + c1
        support = range(max(0, m - n0), min(m, n1) + 1)
        supports.append(list(support))
        laws.append([hypergeom.pmf(x, n0 + n1, m, n1) for x in support])
    observed = sum(c1 for n0, n1, c1 in zip(nb, na, ca, strict=True) if n0 > 0 and n1 > 0)
    total = 0.0
    for combo in itertools.product(*[range(len(s)) for s in supports]):
        value = sum(supports[i][j] for i, j in enumerate(combo))
        prob = float(np.prod([laws[i][j] for i, j in enumerate(combo)]))
        if (value <= observed) if fall else (value >= observed):
            total += prob
    return total


def test_stratified_rise_matches_enumeration_and_fisher_for_one_stratum() -> None:
    rng = np.random.default_rng(0)
    for _ in range(40):
        size = int(rng.integers(1, 4))
        nb, na = rng.integers(0, 6, size), rng.integers(1, 6, size)
        cb, ca = rng.binomial(nb, 0.4), rng.binomial(na, 0.5)
        for fall in (False, True):
            expected = _stratified_brute(nb, cb, na, ca, fall) if (nb > 0).any() else 1.0
            got = stratified_rise_p(nb, cb, na, ca, fall=fall)
            assert got == pytest.approx(min(1.0, expected), abs=1e-10)
    one = stratified_rise_p([20], [3], [20], [9])
    assert one == pytest.approx(fisher_exact([[9, 11], [3, 17]], alternative="greater").pvalue)


def test_stratified_rise_agrees_with_mantel_haenszel_on_large_counts() -> None:
    rng = np.random.default_rng(1)
    nb = na = np.full(30, 40)
    rates = rng.uniform(0.05, 0.6, 30)
    cb, ca = rng.binomial(nb, rates), rng.binomial(na, np.minimum(rates + 0.05, 1))
    tables = [np.array([[a, n - a], [b, n - b]]) for a, b, n in zip(ca, cb, na, strict=True)]
    mh = contingency.StratifiedTable(tables).test_null_odds(correction=True)
    z = np.sign(ca.sum() - (ca + cb).sum() / 2) * np.sqrt(mh.statistic)
    from scipy.stats import norm

    assert stratified_rise_p(nb, cb, na, ca) == pytest.approx(norm.sf(z), rel=0.15)


def test_stratified_rise_ignores_cells_one_run_lacks() -> None:
    with_missing = stratified_rise_p([20, 0, 20], [3, 0, 5], [20, 20, 0], [9, 20, 0])
    assert with_missing == pytest.approx(stratified_rise_p([20], [3], [20], [9]))
    assert stratified_rise_p([0, 0], [0, 0], [10, 10], [5, 5]) == 1.0


def test_scores_have_the_conditional_laws_moments() -> None:
    scores = independent_scores([[20, 0]], [[5, 0]], [[10, 4]], [[6, 2]])
    law = hypergeom(30, 11, 10)
    assert scores.mean[0, 0] == pytest.approx(law.mean())
    assert scores.variance[0, 0] == pytest.approx(law.var())
    assert scores.variance[0, 1] == 0.0  # the baseline has no rollout there
    draws = scores.draw(20_000, np.random.default_rng(2))
    assert draws[:, 0, 0].mean() == pytest.approx(law.mean(), abs=0.03)
    assert (draws[:, 0, 1] == 2).all()
    paired = paired_scores([[3]], [[1]])
    assert paired.mean[0, 0] == 2.0 and paired.variance[0, 0] == 1.0
    assert paired.draw(20_000, np.random.default_rng(3))[:, 0, 0].var() == pytest.approx(
        binom(4, 0.5).var(), rel=0.05
    )


def test_contrast_is_zero_for_the_same_rise_everywhere() -> None:
    assert contrast_z(2.0, 4.0, 10.0, 20.0) == pytest.approx(0.0)
    assert contrast_z(4.0, 4.0, 0.0, 0.0) == pytest.approx(2.0)  # no rest: U / sqrt(V)
    assert contrast_z(1.0, 0.0, 3.0, 5.0) == 0.0  # no evidence inside


def _exact_scan_p(scores, max_window: int) -> float:
    """P(max window z >= observed) by enumerating the product of the cells' laws (tiny grid)."""
    from pytest_pbs.core.stats.rise_scan import window_contrasts

    gone = np.zeros(scores.observed.shape, dtype=bool)
    observed = window_contrasts(scores.score, scores.variance, gone, max_window)[1].max()
    failures, successes, n_after = (a.ravel() for a in scores.law)
    supports = [
        list(range(max(0, n - s), min(f, n) + 1))
        for f, s, n in zip(failures, successes, n_after, strict=True)
    ]
    total = 0.0
    for combo in itertools.product(*supports):
        prob = float(
            np.prod(
                [
                    hypergeom.pmf(x, f + s, f, n)
                    for x, f, s, n in zip(combo, failures, successes, n_after, strict=True)
                ]
            )
        )
        u = np.asarray(combo, dtype=float).reshape(scores.observed.shape) - scores.mean
        if window_contrasts(u, scores.variance, gone, max_window)[1].max() >= observed - 1e-9:
            total += prob
    return total


def test_scan_p_value_is_the_exact_conditional_p_value() -> None:
    nb = np.array([[3, 3], [3, 3]])
    scores = independent_scores(nb, [[0, 1], [1, 0]], [[3, 3], [3, 3]], [[3, 1], [0, 1]])
    exact = _exact_scan_p(scores, max_window=2)
    draws = scores.draw(40_000, np.random.default_rng(4))
    got = rise_scan(scores, draws, np.zeros((2, 2), dtype=bool), max_window=2).p_value
    assert got == pytest.approx(exact, abs=4 * np.sqrt(exact * (1 - exact) / 40_000) + 1e-4)


def test_set_contrast_p_matches_enumeration() -> None:
    scores = paired_scores([[3, 1], [0, 1]], [[0, 1], [1, 1]])
    inside = np.array([[True, False], [False, False]])
    rest = ~inside
    z_obs, got = set_contrast_p(scores, scores.draw(40_000, np.random.default_rng(5)), inside, rest)
    d = scores.law[0].ravel()
    total = 0.0
    for combo in itertools.product(*[range(k + 1) for k in d]):
        prob = float(np.prod([binom.pmf(x, k, 0.5) for x, k in zip(combo, d, strict=True)]))
        u = np.asarray(combo, dtype=float).reshape(2, 2) - scores.mean
        v = scores.variance
        z = contrast_z(u[inside].sum(), v[inside].sum(), u[rest].sum(), v[rest].sum())
        total += prob * (z >= z_obs - 1e-9)
    assert got == pytest.approx(total, abs=4 * np.sqrt(total * (1 - total) / 40_000) + 1e-4)


def test_the_scan_finds_a_planted_rise_and_stops_after_it() -> None:
    rng = np.random.default_rng(6)
    n = np.full((7, 7), 20)
    before = rng.binomial(n, 0.15)
    truth = np.full((7, 7), 0.15)
    truth[4:6, 1:3] = 0.7
    after = rng.binomial(n, truth)
    scores = independent_scores(n, before, n, after)
    scan = rise_scan(scores, scores.draw(999, rng), np.zeros((7, 7), bool), level=0.05)
    assert scan.p_value == pytest.approx(1 / 1000)
    assert {(4, 1), (5, 2)} <= set(scan.accepted[0].cells())
    assert len(scan.accepted) <= 2
    fall = rise_scan(scores, scores.draw(999, rng), np.zeros((7, 7), bool), fall=True)
    assert fall.p_value > 0.05


def test_permutations_leave_room_below_the_smallest_holm_level() -> None:
    for family in (2, 3, 10, 40):
        for alpha in (0.01, 0.05, 0.1):
            r = permutations_for(family, alpha)
            assert 1 / (r + 1) <= alpha / family / 10
