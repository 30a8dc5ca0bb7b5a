"""Prediction-powered rates and the real-trial statistics, against hand-computed values and
independent references (``ppi_py``, scipy, statsmodels, brute force), and by simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from pytest_pbs.core.stats import sim2real

Y = [1, 1, 0, 0, 1]
F = [1, 0, 0, 0, 1]
F_SIM = [1, 0, 0, 1, 0, 0, 0, 1, 0, 0]


def test_plain_ppi_matches_the_hand_computed_case() -> None:
    # lam = 1: 0.3 + mean(y - f) = 0.3 + 0.2; se^2 = 0.21/10 + 0.16/5 = 0.053
    est = sim2real.ppi_rate(Y, F, F_SIM, 0.05, lam=1.0, pseudo=0)
    assert est.estimate == pytest.approx(0.5)
    assert est.se == pytest.approx(math.sqrt(0.053))
    half = 1.959963984540054 * math.sqrt(0.053)
    assert (est.low, est.high) == pytest.approx((0.5 - half, 0.5 + half))


def test_tuned_ppi_matches_the_hand_computed_case() -> None:
    # cov(y, f) = 2/5 - 0.6 * 0.4 = 0.16; var(f) over all 15 outcomes = (15/14)(1/3)(2/3);
    # lam = 0.16 / ((1 + 5/10) var) = 0.448; estimate = 0.448 * 0.3 + 0.6 - 0.448 * 0.4
    est = sim2real.ppi_rate(Y, F, F_SIM, 0.05, pseudo=0, shrink=False)
    assert est.lam == pytest.approx(0.448)
    assert est.estimate == pytest.approx(0.448 * 0.3 + 0.6 - 0.448 * 0.4)


@pytest.mark.slow  # importing ppi_py (numba, scikit-learn) takes seconds
@pytest.mark.parametrize("case", range(8))
def test_ppi_matches_ppi_py(case: int) -> None:
    ppi_py = pytest.importorskip("ppi_py")
    rng = np.random.default_rng(case)
    n, big_n = int(rng.integers(8, 60)), int(rng.integers(60, 600))
    f = (rng.random(n) < rng.uniform(0.2, 0.8)).astype(float)
    y = np.where(rng.random(n) < rng.uniform(0.5, 0.95), f, 1 - f)
    f_sim = (rng.random(big_n) < f.mean()).astype(float)
    for lam in (None, 1.0, 0.0):
        mine = sim2real.ppi_rate(y, f, f_sim, 0.1, lam=lam, pseudo=0, shrink=False)
        low, high = ppi_py.ppi_mean_ci(y, f, f_sim, alpha=0.1, lam=lam)
        point = ppi_py.ppi_mean_pointestimate(y, f, f_sim, lam=lam)
        assert mine.estimate == pytest.approx(float(np.squeeze(point)), abs=1e-12)
        if float(np.squeeze(low)) > 0 and float(np.squeeze(high)) < 1:
            assert mine.low == pytest.approx(float(np.squeeze(low)), abs=1e-12)
            assert mine.high == pytest.approx(float(np.squeeze(high)), abs=1e-12)


def test_ppi_without_simulation_weight_is_agresti_coull() -> None:
    rng = np.random.default_rng(3)
    y = (rng.random(25) < 0.3).astype(float)
    f = (rng.random(25) < 0.5).astype(float)
    est = sim2real.ppi_rate(y, f, np.zeros(100), lam=0.0)
    assert (est.low, est.high) == pytest.approx(sim2real.agresti_coull_interval(int(y.sum()), 25))
    only = sim2real.real_only_rate(y)
    assert (only.low, only.high) == (est.low, est.high)


def test_agresti_coull_and_clopper_pearson_match_statsmodels() -> None:
    proportion = pytest.importorskip("statsmodels.stats.proportion")
    for k, n in [(0, 20), (3, 20), (17, 25), (40, 40), (5, 11)]:
        exact = proportion.proportion_confint(k, n, alpha=0.05, method="beta")
        assert sim2real.clopper_pearson_interval(k, n) == pytest.approx(exact, abs=1e-9)
        # statsmodels' Agresti-Coull adds z^2/2 (1.92) of each, ours 2: the same to 1e-2
        ac = proportion.proportion_confint(k, n, alpha=0.05, method="agresti_coull")
        assert sim2real.agresti_coull_interval(k, n) == pytest.approx(ac, abs=1e-2)


def test_real_contrast_uses_fishers_exact_test() -> None:
    y_in, y_out = [1] * 14 + [0] * 6, [1] * 3 + [0] * 17
    c = sim2real.real_contrast(y_in, y_out)
    expected = stats.fisher_exact([[14, 6], [3, 17]], alternative="greater").pvalue
    assert c.p_value == pytest.approx(expected)
    assert c.difference == pytest.approx(0.55)
    assert c.confirmed and c.low > 0


def test_ppi_contrast_adds_errors_in_quadrature() -> None:
    a = sim2real.RateEstimate(0.6, 0.4, 0.8, "ppi", 20, 300, 0.5, 0.1, 0.05)
    b = sim2real.RateEstimate(0.1, 0.0, 0.3, "ppi", 20, 600, 0.5, 0.05, 0.05)
    c = sim2real.ppi_contrast(a, b)
    se = math.hypot(0.1, 0.05)
    assert c.low == pytest.approx(0.5 - 1.959963984540054 * se)
    assert c.p_value == pytest.approx(stats.norm.sf(0.5 / se))


def test_pearson_r_matches_scipy_and_refuses_constants() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.random(30), rng.random(30)
    assert sim2real.pearson_r(a, b) == pytest.approx(stats.pearsonr(a, b).statistic)
    assert sim2real.pearson_r([1, 1, 1], [0, 1, 0]) is None


def _mmrv_brute(sim: list[float], real: list[float]) -> float:
    total = 0.0
    for i in range(len(sim)):
        worst = 0.0
        for j in range(len(sim)):
            if (sim[i] < sim[j]) != (real[i] < real[j]):
                worst = max(worst, abs(real[i] - real[j]))
        total += worst
    return total / len(sim)


def test_mmrv_hand_case_and_brute_force() -> None:
    # sim orders A < B < C, real orders B < A < C: A and B swapped, |0.5 - 0.3| = 0.2 each
    assert sim2real.mmrv([0.1, 0.2, 0.9], [0.5, 0.3, 0.8]) == pytest.approx(0.4 / 3)
    assert sim2real.mmrv([0.1, 0.2, 0.9], [0.2, 0.3, 0.8]) == 0.0
    rng = np.random.default_rng(5)
    for _ in range(20):
        s, r = list(rng.random(7)), list(rng.random(7))
        assert sim2real.mmrv(s, r) == pytest.approx(_mmrv_brute(s, r))


def test_allocation_splits_and_sizes() -> None:
    split = sim2real.allocate_trials(0.6, 0.01, total=40)
    assert split.n_region + split.n_outside == 40
    assert split.n_region >= split.n_outside >= 10  # at least a quarter each
    sized = sim2real.allocate_trials(0.5, 0.1, half_width=0.1)
    assert sized.half_width_region <= 0.1 and sized.half_width_outside <= 0.1
    fewer = sim2real.allocate_trials(0.5, 0.1, total=sized.n_region + sized.n_outside - 20)
    assert max(fewer.half_width_region, fewer.half_width_outside) > 0.1
    with pytest.raises(ValueError, match="exactly one"):
        sim2real.allocate_trials(0.5, 0.1)


def test_betting_interval_contains_the_mean_of_easy_cases() -> None:
    low, high = sim2real.betting_interval(np.zeros(30))
    assert low == 0.0 and 0 < high < 0.3
    low, high = sim2real.betting_interval(np.r_[np.ones(15), np.zeros(15)])
    assert low < 0.5 < high


def _pairs(
    rng: np.random.Generator, n: int, big_n: int, p_sim: float, p_real: float, agree: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Synthetic pairs: y copies f with probability ``agree``, else is its own draw."""
    f = (rng.random(n) < p_sim).astype(float)
    own = (rng.random(n) < p_real).astype(float)
    y = np.where(rng.random(n) < agree, f, own)
    f_sim = (rng.random(big_n) < p_sim).astype(float)
    truth = agree * p_sim + (1 - agree) * p_real
    return y, f, f_sim, truth


@pytest.mark.slow
@pytest.mark.parametrize(
    ("n", "p_sim", "p_real", "agree"),
    [(20, 0.55, 0.8, 0.7), (20, 0.05, 0.3, 0.3), (40, 0.3, 0.3, 0.0), (12, 0.5, 0.9, 0.9)],
)
def test_intervals_cover_at_nominal_level(
    n: int, p_sim: float, p_real: float, agree: float
) -> None:
    rng = np.random.default_rng([n, int(100 * p_sim), int(100 * agree)])
    repeats = 2000
    hits = {"ppi": 0, "finite": 0}
    for _ in range(repeats):
        y, f, f_sim, truth = _pairs(rng, n, 300, p_sim, p_real, agree)
        tuned = sim2real.ppi_rate(y, f, f_sim)
        finite = sim2real.ppi_rate_finite(y, f, f_sim)
        hits["ppi"] += tuned.low <= truth <= tuned.high
        hits["finite"] += finite.low <= truth <= finite.high
    # 2000 repeats: a Monte Carlo standard error of 0.005 at 0.95
    assert hits["ppi"] / repeats >= 0.94
    assert hits["finite"] / repeats >= 0.95
