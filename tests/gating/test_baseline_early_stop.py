"""The early decision against a baseline: its rejection rule against the fixed-sample Monte
Carlo test, its acceptance statistic against the formula, and its error rates by simulation
(test doubles: synthetic paired Bernoulli runs)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pytest_pbs.core.stats.baseline_sequential import (
    BaselineDesign,
    StagePairs,
    acceptance_llr,
    baseline_looks,
)

N, K = 7, 20


def _field() -> np.ndarray:
    field = np.full((N, N), 0.15)
    field[1:3, 1:3] = 0.55
    return field


def synthetic_stages(
    candidate: np.ndarray, coupling: float, design: BaselineDesign, rng: np.random.Generator
) -> list[StagePairs]:
    """Test double: the baseline from the reference field, the candidate reusing its outcome
    noise with probability ``coupling`` (same run seed)."""
    noise = rng.random((N, N, K))
    fresh = rng.random((N, N, K))
    cand = np.where(rng.random((N, N, K)) < coupling, noise, fresh) < candidate[:, :, None]
    base = noise < _field()[:, :, None]
    out = []
    for a, b in design.bounds:
        c, s = cand[:, :, a:b], base[:, :, a:b]
        out.append(StagePairs((c & ~s).sum(2), (~c & s).sum(2), (~s).sum(2), N * N * (b - a)))
    return out


def test_acceptance_is_the_mixture_over_2x2_windows() -> None:
    rng = np.random.default_rng(0)
    successes = rng.integers(0, 6, size=(3, 3))
    worse = rng.binomial(successes, 0.2)
    pi0 = (worse.sum() + 0.5) / (successes.sum() + 1)
    pi1 = pi0 + 0.3
    terms = []
    for r in range(2):
        for c in range(2):
            w, s = worse[r : r + 2, c : c + 2].sum(), successes[r : r + 2, c : c + 2].sum()
            terms.append(w * math.log(pi1 / pi0) + (s - w) * math.log((1 - pi1) / (1 - pi0)))
    expected = math.log(np.mean(np.exp(terms)))
    assert acceptance_llr(worse, successes, 0.3) == pytest.approx(expected, rel=1e-12)


def test_one_stage_is_the_fixed_sample_monte_carlo_test() -> None:
    design = BaselineDesign(stages=1, k=K, permutations=199)
    rng = np.random.default_rng(1)
    for index in range(20):
        after = _field()
        after[4:6, 4:6] += 0.25 * (index % 2)
        stages = synthetic_stages(after, 0.5, design, rng)
        look = baseline_looks(stages, design, seed=index)[0]
        from pytest_pbs.core.stats.baseline_sequential import _stage_rng, _statistic

        d = (stages[0].worse + stages[0].better).astype(float)
        null = _statistic(_stage_rng(index, 1).binomial(d.astype(int), 0.5, (199, N, N)), d, 3)
        p = (1 + np.count_nonzero(null >= look.statistic - 1e-9)) / 200
        assert (look.decision == "fail") == (p <= 0.05)


def test_an_unchanged_deterministic_candidate_passes_early_a_grown_one_fails_early() -> None:
    design = BaselineDesign(stages=10, k=K)
    same = baseline_looks(
        synthetic_stages(_field(), 1.0, design, np.random.default_rng(2)), design, 2
    )
    assert same[-1].decision == "pass" and same[-1].k_per_cell <= K // 2
    grown = _field()
    grown[1:3, 3:5] = 0.6
    looks = baseline_looks(
        synthetic_stages(grown, 1.0, design, np.random.default_rng(3)), design, 3
    )
    assert looks[-1].decision == "fail" and looks[-1].k_per_cell <= K // 2


@pytest.mark.slow
def test_same_policy_false_alarms_stay_below_alpha_under_optional_stopping() -> None:
    design = BaselineDesign(stages=10, k=K, permutations=199)
    runs, alarms = 200, 0
    for index in range(runs):
        rng = np.random.default_rng([4, index])
        alarms += (
            baseline_looks(synthetic_stages(_field(), 0.5, design, rng), design, index)[-1].decision
            == "fail"
        )
    assert alarms / runs <= 0.05 + 2 * math.sqrt(0.05 * 0.95 / runs)
