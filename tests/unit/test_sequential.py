"""The group-sequential scan of ``--pbs-early-stop`` (core/stats/sequential.py)."""

from __future__ import annotations

import itertools
import math
from functools import partial

import numpy as np
import pytest
from scipy.stats import binom, norm

from pytest_pbs.core.stats.selection import critical_index, permutation_maxima, window_llrs
from pytest_pbs.core.stats.sequential import (
    PermutationSpending,
    SequentialDesign,
    _most_extreme,
    _stage_rng,
    alpha_spent,
    batch_maxima,
    mixture_llr,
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


def test_mixture_llr_equals_the_brute_force_likelihood_ratio() -> None:
    """Reference: scipy's binomial pmf, cell by cell, averaged over the windows in float64."""
    rng = np.random.default_rng(4)
    counts = rng.integers(0, 6, (5, 5))
    maps = np.stack([rng.binomial(counts, 0.25) for _ in range(4)] + [np.zeros((5, 5), int)])
    rise, side = 0.3, 2
    expected = []
    for m in maps:
        p = m.sum() / counts.sum()
        ratios = []
        for r0, c0 in itertools.product(range(5 - side + 1), repeat=2):
            window = (slice(r0, r0 + side), slice(c0, c0 + side))
            under_spot = binom.pmf(m[window], counts[window], p + rise).prod()
            flat = binom.pmf(m[window], counts[window], p).prod()
            ratios.append(under_spot / flat)
        expected.append(math.log(np.mean(ratios)))
    np.testing.assert_allclose(mixture_llr(maps, counts, rise, side), expected, rtol=1e-9)


def test_mixture_llr_grows_with_the_failures_of_one_window() -> None:
    counts = np.full((6, 6), 4, dtype=np.int64)
    base = np.ones((6, 6), dtype=np.int64)
    hot = base.copy()
    hot[1:3, 1:3] = 3
    values = mixture_llr(np.stack([base, hot]), counts, 0.3, 2)
    assert values[1] > values[0]


def test_a_look_stops_exactly_the_slots_it_spends_ties_included() -> None:
    """``allowed + 1`` paths stop at a look (the observed one's slot goes to a simulated
    path when the observed does not cross), ties broken by index, never more or fewer."""
    values = np.array([5.0, 7.0, 7.0, 7.0, 1.0, 9.0])
    running = np.array([True, True, True, True, True, False])
    boundary, chosen = _most_extreme(values, running, 1, largest=True)
    assert boundary == 7.0 and chosen.tolist() == [False, True, True, False, False, False]
    boundary, chosen = _most_extreme(values, running, 0, largest=False)
    assert boundary == 1.0 and chosen.tolist() == [False, False, False, False, True, False]
    boundary, chosen = _most_extreme(values, running, 7, largest=True)
    assert boundary == float("-inf") and chosen.tolist() == running.tolist()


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
    """No failure at all in 4 rollouts per cell: every window's likelihood ratio is
    0.7 ** 16, so ``L = 16 ln 0.7 = -5.7 < ln 0.04``: the mixture acceptance passes at stage
    1. The scan acceptance against +0.25 with beta 0.03 (the design before it) waits for
    stage 2: a +0.25 spot shows no failure in 1% of its paths, above the 0.9% of beta spent
    by stage 1."""
    zeros = [(np.full((7, 7), 4, dtype=np.int64), np.zeros((7, 7), dtype=np.int64))] * 5
    design = SequentialDesign(stages=5, k=20, alpha=0.05, permutations=199, acceptance="mixture")
    looks = sequential_looks(zeros, design, seed=0)
    assert [look.decision for look in looks] == ["pass"]
    assert looks[0].accept_statistic == pytest.approx(16 * math.log(0.7))
    assert looks[0].accept_boundary == pytest.approx(math.log(0.04))
    scan = SequentialDesign(
        stages=5, k=20, alpha=0.05, permutations=199, rise=0.25, beta=0.03,
        alternatives=200, acceptance="scan",
    )  # fmt: skip
    looks = sequential_looks(zeros, scan, seed=0)
    assert [look.decision for look in looks] == ["continue", "pass"]
    assert looks[1].accept_boundary > 0 == looks[1].statistic
    # The conditional acceptance (the default) learns nothing from stages without a failure:
    # given T = 0 every window's count is 0 under any odds ratio, so the run goes on.
    default = SequentialDesign(stages=5, k=20, alpha=0.05, permutations=199)
    looks = sequential_looks(zeros, default, seed=0)
    assert [look.decision for look in looks] == ["continue"] * 4 + ["pass"]
    assert looks[0].accept_statistic == pytest.approx(0.0, abs=1e-9)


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


@pytest.mark.slow
def test_the_plug_in_design_before_passes_early_at_most_beta_on_its_own_case() -> None:
    """Ville's bound with the pooled rate standing in for the background: fields with a 2x2
    +0.3 blind spot at a random position (test double), rejection off (R = 9 allows none at
    alpha 0.05), pass early at most beta + 3 standard errors of the time, while flat fields of
    the same rate pass early far more often."""
    beta, runs, n = 0.1, 300, 5
    design = SequentialDesign(
        stages=4, k=12, alpha=0.05, permutations=9, rise=0.3, beta=beta, acceptance="mixture"
    )
    rng = np.random.default_rng(11)
    early = {0.0: 0, 0.3: 0}
    for lift in early:
        for run in range(runs):
            rates = np.full((n, n), 0.15)
            if lift:
                row, col = rng.integers(0, n - 1, 2)
                rates[row : row + 2, col : col + 2] += lift
            looks = sequential_looks(_stages(rates, design.bounds, rng), design, seed=run)
            early[lift] += looks[-1].decision == "pass" and looks[-1].stage < 4
    assert early[0.3] / runs <= beta + 3 * math.sqrt(beta * (1 - beta) / runs)
    assert early[0.0] / runs > 0.5


@pytest.mark.slow
def test_conditional_acceptance_equals_the_brute_force_profile() -> None:
    """``r_w`` against scipy's noncentral hypergeometric pmf, profiled by a bounded optimiser,
    on unequal counts with an empty cell; the bound is never below the sup, and close."""
    from scipy.optimize import minimize_scalar
    from scipy.stats import hypergeom, nchypergeom_fisher

    from pytest_pbs.core.stats.acceptance import _shape_statistic

    rng = np.random.default_rng(1)
    n, looks = 4, 3
    counts = rng.integers(1, 4, (looks, n, n))
    counts[1, 0, 0] = 0
    failures = rng.binomial(counts, 0.3)
    failures[:, 1:3, 1:3] = rng.binomial(counts[:, 1:3, 1:3], 0.7)
    for side, lam0 in ((1, 2.2), (2, 1.24), (3, 0.5)):
        profiles = []
        for r in range(n - side + 1):
            for c in range(n - side + 1):

                def minus_llr(lam: float, r: int = r, c: int = c, side: int = side) -> float:
                    total = 0.0
                    for i in range(looks):
                        w = counts[i, r : r + side, c : c + side].sum()
                        x = failures[i, r : r + side, c : c + side].sum()
                        big, t = counts[i].sum(), failures[i].sum()
                        total += nchypergeom_fisher.logpmf(x, big, w, t, np.exp(lam))
                        total -= hypergeom.logpmf(x, big, w, t)
                    return -total

                best = minimize_scalar(
                    minus_llr, bounds=(lam0, lam0 + 40), method="bounded", options={"xatol": 1e-10}
                )
                profiles.append(max(-best.fun, -minus_llr(lam0)))
        expected = np.log(np.mean(np.exp(profiles)))
        got = _shape_statistic(counts, failures[None], side, np.array([lam0]))[0]
        assert expected - 1e-9 <= got <= expected + 0.01


def test_least_logit_rise_and_rate_bounds() -> None:
    from scipy.optimize import brentq

    from pytest_pbs.core.stats.acceptance import least_logit_rise, logit_rise, rate_interval

    grid = np.linspace(1e-4, 0.9999, 200_001)
    for delta, lo, hi in ((0.3, 0.0, 1.0), (0.3, 0.02, 0.1), (0.5, 0.3, 0.4), (0.3, 0.6, 0.9)):
        inside = grid[(grid >= lo) & (grid <= hi)]
        q = np.minimum(inside + delta, 1 - 1e-15)
        brute = np.min(np.log(q / (1 - q)) - np.log(inside / (1 - inside)))
        got = least_logit_rise(delta, np.array([lo]), np.array([hi]))[0]
        assert got <= brute + 1e-6 and (got >= brute - 1e-3 or not np.isfinite(brute))
    assert least_logit_rise(0.3, np.array([0.0]), np.array([1.0]))[0] == pytest.approx(
        logit_rise(0.3)
    )
    assert least_logit_rise(0.3, np.array([0.75]), np.array([0.9]))[0] == np.inf
    lo, hi = rate_interval(np.array([200.0]), np.array([30.0]), 0.01)

    def kl(q: float) -> float:
        p = 0.15
        return 200 * (p * np.log(p / q) + (1 - p) * np.log((1 - p) / (1 - q))) - np.log(100)

    assert lo[0] == pytest.approx(brentq(kl, 1e-9, 0.15), abs=1e-9)
    assert hi[0] == pytest.approx(brentq(kl, 0.15, 1 - 1e-9), abs=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("n", "k", "base", "side", "delta"),
    [(3, 10, 0.65, 1, 0.5), (5, 12, 0.5, 2, 0.3), (5, 20, 0.15, 1, 0.5), (6, 10, 0.02, 3, 0.3)],
)
def test_family_blind_spots_pass_early_at_most_beta(
    n: int, k: int, base: float, side: int, delta: float
) -> None:
    """Off the case the plug-in design was made on (other grids, base rates, K, shapes): a
    blind spot of the family is accepted before the last look at most beta + 2 SE of the time
    (rejection left out, which can only lower the share)."""
    from pytest_pbs.core.stats.acceptance import (
        acceptance_llr,
        design_shapes,
        interval_level,
        ville_beta,
    )

    beta, runs, stages = 0.1, 400, 5
    rng = np.random.default_rng([3, n, k, side])
    bounds = stage_bounds(k, stages)
    counts = np.stack([np.full((n, n), b - a) for a, b in bounds])
    rates = np.full((runs, n, n), base)
    rows, cols = rng.integers(0, n - side + 1, (2, runs))
    for dr in range(side):
        for dc in range(side):
            rates[np.arange(runs), rows + dr, cols + dc] = min(1.0, base + delta)
    failures = rng.binomial(counts[None], rates[:, None])
    shapes = design_shapes(n, 3, 0.3, 0.5)
    level = interval_level(beta, len(bounds))
    passed = np.zeros(runs, dtype=bool)
    for j in range(len(bounds) - 1):
        stat = acceptance_llr(counts[: j + 1], failures[:, : j + 1], shapes, level)
        passed |= stat < math.log(ville_beta(beta))
    assert passed.mean() <= beta + 2 * math.sqrt(beta * (1 - beta) / runs)


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2])
def test_one_look_of_the_permutation_spending_is_the_plain_permutation_test(alpha: float) -> None:
    """At a single (last) look the shared rejection side rejects exactly when the permutation
    p-value ``(1 + #{null >= T}) / (R + 1)`` is at most alpha (brute force, ties included)."""
    rng = np.random.default_rng(8)
    for _ in range(200):
        null = np.round(rng.normal(size=19), 1)
        observed = float(np.round(rng.normal(1.0), 1))
        spending = PermutationSpending.start(alpha, "pocock", 19)
        _, boundary = spending.look(1.0, True, partial(np.array, null))
        p_value = (1 + int((null >= observed).sum())) / 20
        assert spending.rejects(observed, boundary) == (p_value <= alpha + 1e-12)


def test_when_every_running_path_may_stop_the_boundary_rejects_everything() -> None:
    """More slots to spend than paths left: the boundary is -inf and any statistic rejects
    (the baseline decision's own comparison used to give NaN there and never reject)."""
    spending = PermutationSpending.start(1.0, "pocock", 1)
    spent, boundary = spending.look(1.0, True, lambda: np.array([5.0]))
    assert spent == 1.0 and boundary == float("-inf")
    assert spending.rejects(-1e9, boundary)
    untouched = PermutationSpending.start(0.05, "pocock", 99)
    assert untouched.look(0.1, False, lambda: pytest.fail("no boundary yet"))[1] == float("inf")
