"""Real trials against a simulated map: prediction-powered rates, contrasts and agreement.

A few real trials, each paired with the simulated rollout run at the same distractor position
and seed (its *partner*), correct the many simulated outcomes of a region:

* :func:`ppi_rate` -- prediction-powered inference (Angelopoulos et al., *Science* 2023) with
  power tuning (PPI++, Angelopoulos, Duchi & Zrnic 2023): the estimate
  ``lam * mean(f_sim) + mean(y - lam * f)``, ``f_sim`` the simulated outcomes of the region
  not paired, ``(y, f)`` the real outcomes and their partners, ``lam`` in ``[0, 1]`` chosen from
  the data to minimise the variance (``lam = 0`` is the real-only estimate, ``lam = 1`` plain
  PPI). Its interval is the CLT one; ``pseudo > 0`` adds pseudo-pairs to the variance (and the
  interval's centre) the way Agresti and Coull add pseudo-trials to a binomial rate: at
  ``lam = 0`` the interval is exactly the Agresti--Coull interval of the real trials alone.
* :func:`ppi_rate_finite` -- plain PPI (``lam = 1``) with a finite-sample interval: an exact
  Clopper--Pearson interval for the simulated mean plus a betting interval (Waudby-Smith &
  Ramdas 2024) for the mean of the rectifier ``y - f``, valid at every sample size.
* :func:`real_only_rate` -- the real trials alone (Agresti--Coull, and Clopper--Pearson).
* :func:`real_contrast`, :func:`ppi_contrast` -- is the real rate in the region above the rate
  outside it? Fisher's exact test and an Agresti--Caffo interval on the real outcomes; the
  difference of the two regions' PPI estimates with its interval.
* :func:`pearson_r`, :func:`mmrv` -- sim-real agreement (SimplerEnv's Pearson r and mean
  maximum rank violation).
* :func:`allocate_trials` -- how many real trials in the region and outside it for a stated
  interval half-width (or how to split a stated total).

Pure numpy / scipy; no simulator, no files.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Allocation",
    "Contrast",
    "RateEstimate",
    "agresti_coull_interval",
    "allocate_trials",
    "betting_interval",
    "clopper_pearson_interval",
    "mmrv",
    "pearson_r",
    "ppi_contrast",
    "ppi_rate",
    "ppi_rate_finite",
    "real_contrast",
    "real_only_exact",
    "real_only_rate",
]


def _z(alpha: float) -> float:
    from scipy.special import ndtri

    return float(ndtri(1.0 - alpha / 2.0))


def _check_alpha(alpha: float) -> None:
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")


def _binary(values: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float).reshape(-1)
    if array.size and not np.all((array == 0.0) | (array == 1.0)):
        raise ValueError(f"{name} must hold 0/1 outcomes only")
    return array


@dataclass(frozen=True)
class RateEstimate:
    """A failure rate with its two-sided interval.

    Attributes
    ----------
    estimate : float
        The point estimate.
    low, high : float
        The interval, clipped to ``[0, 1]``.
    method : str
        ``"ppi"`` (power-tuned, CLT), ``"ppi-finite"`` (plain PPI, finite-sample),
        ``"real-only"`` (Agresti--Coull) or ``"real-only-exact"`` (Clopper--Pearson).
    n_real, n_sim : int
        Real trials and (unpaired) simulated rollouts used.
    lam : float
        The weight of the simulation (0: none).
    se : float
        The standard error the interval came from (``nan`` for the finite-sample methods).
    alpha : float
        One minus the interval's coverage.
    """

    estimate: float
    low: float
    high: float
    method: str
    n_real: int
    n_sim: int
    lam: float
    se: float
    alpha: float

    @property
    def width(self) -> float:
        """``high - low``."""
        return self.high - self.low


def _clip(value: float) -> float:
    return min(1.0, max(0.0, value))


def agresti_coull_interval(failures: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    """The Agresti--Coull interval: the Wald interval after adding 2 failures and 2 successes.

    (Exactly ``z**2 / 2`` of each is Agresti and Coull's rule; 2 is its usual 95% form and what
    :func:`ppi_rate` adds at ``lam = 0``.) ``n = 0`` gives ``(0, 1)``.
    """
    _check_alpha(alpha)
    if n <= 0:
        return (0.0, 1.0)
    centre = (failures + 2.0) / (n + 4.0)
    half = _z(alpha) * math.sqrt(centre * (1.0 - centre) / (n + 4.0))
    return (_clip(centre - half), _clip(centre + half))


def clopper_pearson_interval(failures: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    """The exact (Clopper--Pearson) interval of a binomial rate; ``n = 0`` gives ``(0, 1)``."""
    from scipy.special import betaincinv

    _check_alpha(alpha)
    if n <= 0:
        return (0.0, 1.0)
    low = 0.0 if failures == 0 else float(betaincinv(failures, n - failures + 1, alpha / 2))
    high = 1.0 if failures == n else float(betaincinv(failures + 1, n - failures, 1 - alpha / 2))
    return (low, high)


def real_only_rate(y: Sequence[float] | np.ndarray, alpha: float = 0.05) -> RateEstimate:
    """The real trials alone: their mean with the Agresti--Coull interval."""
    outcomes = _binary(y, "y")
    n = int(outcomes.size)
    failures = int(outcomes.sum())
    low, high = agresti_coull_interval(failures, n, alpha)
    estimate = failures / n if n else float("nan")
    centre = (failures + 2.0) / (n + 4.0)
    se = math.sqrt(centre * (1.0 - centre) / (n + 4.0)) if n else float("nan")
    return RateEstimate(estimate, low, high, "real-only", n, 0, 0.0, se, alpha)


def real_only_exact(y: Sequence[float] | np.ndarray, alpha: float = 0.05) -> RateEstimate:
    """The real trials alone with the exact Clopper--Pearson interval."""
    outcomes = _binary(y, "y")
    n, failures = int(outcomes.size), int(outcomes.sum())
    low, high = clopper_pearson_interval(failures, n, alpha)
    estimate = failures / n if n else float("nan")
    return RateEstimate(estimate, low, high, "real-only-exact", n, 0, 0.0, float("nan"), alpha)


def _weighted_moments(
    y: np.ndarray, f: np.ndarray, pseudo: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The labelled pairs plus ``pseudo`` weight on each of (0,0), (0,1), (1,0), (1,1)."""
    if pseudo <= 0:
        return y, f, np.ones_like(y)
    extra_y = np.array([0.0, 1.0, 0.0, 1.0])
    extra_f = np.array([0.0, 0.0, 1.0, 1.0])
    weights = np.concatenate([np.ones_like(y), np.full(4, pseudo)])
    return np.concatenate([y, extra_y]), np.concatenate([f, extra_f]), weights


def _tuned_lambda(y: np.ndarray, f: np.ndarray, w: np.ndarray, f_sim: np.ndarray) -> float:
    """PPI++'s variance-minimising weight for a mean, clipped to ``[0, 1]``.

    ``cov(y, f) / ((1 + n / N) var(f))`` with the covariance over the (weighted) labelled pairs
    and the variance of ``f`` over labelled and unlabelled outcomes together, as ``ppi_py``
    computes it.
    """
    n_eff = float(w.sum())
    big_n = f_sim.size
    theta = float(np.average(y - f, weights=w)) + (float(f_sim.mean()) if big_n else 0.0)
    gy, gf = y - theta, f - theta
    cov = float(np.sum(w * (gy - np.average(gy, weights=w)) * (gf - np.average(gf, weights=w))))
    cov /= n_eff
    pooled_f = np.concatenate([f, f_sim])
    pooled_w = np.concatenate([w, np.ones(big_n)])
    mean_f = np.average(pooled_f, weights=pooled_w)
    var_f = float(np.sum(pooled_w * (pooled_f - mean_f) ** 2) / (pooled_w.sum() - 1.0))
    if var_f <= 0 or big_n == 0:
        return 0.0
    return min(1.0, max(0.0, cov / ((1.0 + n_eff / big_n) * var_f)))


def ppi_rate(
    y: Sequence[float] | np.ndarray,
    f: Sequence[float] | np.ndarray,
    f_sim: Sequence[float] | np.ndarray,
    alpha: float = 0.05,
    *,
    lam: float | None = None,
    pseudo: float = 1.0,
    shrink: bool = True,
) -> RateEstimate:
    """The prediction-powered failure rate of a region, with its CLT interval.

    Parameters
    ----------
    y
        Real outcomes of the region's trials (1 = failure).
    f
        The simulated outcome of each trial's partner rollout (same position and seed).
    f_sim
        Simulated outcomes of the region's other rollouts (the partners left out).
    alpha
        One minus the interval's coverage.
    lam
        The simulation's weight; ``None`` tunes it (PPI++), ``1`` is plain PPI, ``0`` real-only.
    pseudo
        Weight of each of four pseudo-pairs ``(y, f)`` in {0, 1}^2 added for the interval (its
        centre and variance); ``0`` is ``ppi_py``'s ``ppi_mean_ci`` exactly. The point estimate
        and the tuning of ``lam`` never use them.
    shrink
        Shrink the tuned ``lam`` by ``max(0, 1 - 1 / (n r**2))``, ``r`` the correlation of
        ``y`` and ``f`` over the ``n`` pairs (a positive-part Stein factor): a weight tuned on
        a few pairs is noisy, and where simulation and reality do not agree its noise alone
        would widen the interval past the real trials' own. ``False`` is PPI++ as published.

    Returns
    -------
    RateEstimate
        ``method="ppi"``.
    """
    _check_alpha(alpha)
    ys, fs = _binary(y, "y"), np.asarray(f, dtype=float).reshape(-1)
    unl = np.asarray(f_sim, dtype=float).reshape(-1)
    if ys.size != fs.size:
        raise ValueError(f"y and f must pair up: {ys.size} outcomes, {fs.size} partners")
    if ys.size == 0:
        return RateEstimate(
            float("nan"), 0.0, 1.0, "ppi", 0, int(unl.size), 0.0, float("nan"), alpha
        )
    wy, wf, w = _weighted_moments(ys, fs, pseudo)
    # tuned on the real pairs alone: pseudo-pairs would pull it towards 1 where f barely varies
    weight = _tuned_lambda(ys, fs, np.ones_like(ys), unl) if lam is None else float(lam)
    if lam is None and shrink:
        r = pearson_r(ys, fs) if ys.size > 2 else None
        weight *= 0.0 if r is None else max(0.0, 1.0 - 1.0 / (ys.size * r * r + 1e-300))
    sim_mean = float(unl.mean()) if unl.size else 0.0
    estimate = weight * sim_mean + float(np.mean(ys - weight * fs))
    rect = wy - weight * wf
    rect_mean = float(np.average(rect, weights=w))
    rect_var = float(np.average((rect - rect_mean) ** 2, weights=w))
    sim_var = float(np.var(weight * unl)) / unl.size if unl.size else 0.0
    se = math.sqrt(sim_var + rect_var / float(w.sum()))
    centre = weight * sim_mean + rect_mean
    half = _z(alpha) * se
    low, high = _clip(centre - half), _clip(centre + half)
    low, high = min(low, _clip(estimate)), max(high, _clip(estimate))
    return RateEstimate(estimate, low, high, "ppi", int(ys.size), int(unl.size), weight, se, alpha)


def betting_interval(
    values: Sequence[float] | np.ndarray, alpha: float = 0.05, *, grid: int = 2001
) -> tuple[float, float]:
    """A finite-sample interval for the mean of values in ``[0, 1]`` (hedged betting).

    Waudby-Smith and Ramdas (2024), the hedged capital process with their predictable
    plug-in bets: a candidate mean ``m`` is excluded when the final capital
    ``(K+(m) + K-(m)) / 2`` reaches ``1 / alpha``. Under ``m`` it is a nonnegative martingale
    started at 1, so by Markov's inequality the interval covers the mean of independent values
    with probability at least ``1 - alpha`` at every sample size. Candidates are a grid of
    ``grid`` points (the interval is widened by the grid's spacing).
    """
    _check_alpha(alpha)
    x = np.asarray(values, dtype=float).reshape(-1)
    if x.size == 0:
        return (0.0, 1.0)
    if np.any((x < 0) | (x > 1)):
        raise ValueError("betting_interval needs values in [0, 1]")
    n = x.size
    index = np.arange(1, n + 1)
    running_mean = (0.5 + np.cumsum(x)) / (index + 1)
    running_var = (0.25 + np.cumsum((x - running_mean) ** 2)) / (index + 1)
    previous_var = np.concatenate([[0.25], running_var[:-1]])
    bets = np.sqrt(2.0 * math.log(2.0 / alpha) / (n * previous_var))
    m = np.linspace(0.0, 1.0, grid)[:, None]
    up = np.minimum(bets[None, :], 0.5 / np.maximum(m, 1e-12))
    down = np.minimum(bets[None, :], 0.5 / np.maximum(1.0 - m, 1e-12))
    with np.errstate(divide="ignore"):
        log_up = np.sum(np.log1p(up * (x[None, :] - m)), axis=1)
        log_down = np.sum(np.log1p(-down * (x[None, :] - m)), axis=1)
    capital = np.logaddexp(log_up, log_down) + math.log(0.5)
    kept = np.flatnonzero(capital < math.log(1.0 / alpha))
    if kept.size == 0:
        centre = float(x.mean())
        return (centre, centre)
    step = 1.0 / (grid - 1)
    return (_clip(float(m[kept[0], 0]) - step), _clip(float(m[kept[-1], 0]) + step))


def ppi_rate_finite(
    y: Sequence[float] | np.ndarray,
    f: Sequence[float] | np.ndarray,
    f_sim: Sequence[float] | np.ndarray,
    alpha: float = 0.05,
    *,
    sim_share: float = 0.2,
) -> RateEstimate:
    """Plain PPI (``lam = 1``) with an interval valid at every sample size.

    The interval is ``[L_sim + L_rect, U_sim + U_rect]``: the exact Clopper--Pearson interval
    of the simulated mean at level ``sim_share * alpha`` plus the betting interval
    (:func:`betting_interval`) of the rectifier ``y - f`` at ``(1 - sim_share) * alpha``; by the
    union bound both hold together with probability at least ``1 - alpha``. Binary outcomes
    only. Unlike :func:`ppi_rate` it never down-weights the simulation, so it is wider than the
    real trials' own interval where simulation and reality disagree.
    """
    _check_alpha(alpha)
    ys, fs, unl = _binary(y, "y"), _binary(f, "f"), _binary(f_sim, "f_sim")
    if ys.size != fs.size:
        raise ValueError(f"y and f must pair up: {ys.size} outcomes, {fs.size} partners")
    sim_low, sim_high = clopper_pearson_interval(int(unl.sum()), int(unl.size), sim_share * alpha)
    sim_mean = float(unl.mean()) if unl.size else float("nan")
    if ys.size == 0:
        estimate, rect_low, rect_high = float("nan"), -1.0, 1.0
    else:
        rect_low, rect_high = betting_interval((ys - fs + 1.0) / 2.0, (1.0 - sim_share) * alpha)
        rect_low, rect_high = 2.0 * rect_low - 1.0, 2.0 * rect_high - 1.0
        estimate = sim_mean + float(np.mean(ys - fs))
    low, high = _clip(sim_low + rect_low), _clip(sim_high + rect_high)
    return RateEstimate(
        estimate, low, high, "ppi-finite", int(ys.size), int(unl.size), 1.0, float("nan"), alpha
    )


@dataclass(frozen=True)
class Contrast:
    """Region minus outside: a difference of failure rates, its interval and a one-sided test.

    Attributes
    ----------
    difference : float
        Rate in the region minus rate outside.
    low, high : float
        Two-sided interval of the difference.
    p_value : float
        One-sided p-value of "the region's rate is not above the outside rate".
    confirmed : bool
        Whether the interval's lower end is above 0 (the blind spot is confirmed at
        one-sided level ``alpha / 2``).
    method : str
        ``"real-only"`` (Fisher's exact test, Agresti--Caffo interval) or ``"ppi"``.
    """

    difference: float
    low: float
    high: float
    p_value: float
    confirmed: bool
    method: str


def real_contrast(
    y_region: Sequence[float] | np.ndarray,
    y_outside: Sequence[float] | np.ndarray,
    alpha: float = 0.05,
) -> Contrast:
    """Region against outside on the real outcomes alone.

    Fisher's exact one-sided test (``scipy.stats.fisher_exact``, ``alternative="greater"``)
    and the Agresti--Caffo interval of the difference (one failure and one success added to
    each group).
    """
    from scipy.stats import fisher_exact

    _check_alpha(alpha)
    a, b = _binary(y_region, "y_region"), _binary(y_outside, "y_outside")
    c_in, n_in, c_out, n_out = int(a.sum()), int(a.size), int(b.sum()), int(b.size)
    if n_in == 0 or n_out == 0:
        return Contrast(float("nan"), -1.0, 1.0, 1.0, False, "real-only")
    table = [[c_in, n_in - c_in], [c_out, n_out - c_out]]
    p_value = float(fisher_exact(table, alternative="greater").pvalue)
    p1, p2 = (c_in + 1.0) / (n_in + 2.0), (c_out + 1.0) / (n_out + 2.0)
    half = _z(alpha) * math.sqrt(p1 * (1 - p1) / (n_in + 2.0) + p2 * (1 - p2) / (n_out + 2.0))
    low, high = max(-1.0, p1 - p2 - half), min(1.0, p1 - p2 + half)
    return Contrast(c_in / n_in - c_out / n_out, low, high, p_value, low > 0, "real-only")


def ppi_contrast(region: RateEstimate, outside: RateEstimate) -> Contrast:
    """The difference of two independent :func:`ppi_rate` estimates, with its CLT interval.

    The standard errors add in quadrature; the p-value is the one-sided normal tail of the
    difference over that error.
    """
    from scipy.special import ndtr

    if not (math.isfinite(region.se) and math.isfinite(outside.se)):
        return Contrast(float("nan"), -1.0, 1.0, 1.0, False, "ppi")
    difference = region.estimate - outside.estimate
    se = math.hypot(region.se, outside.se)
    half = _z(region.alpha) * se
    low, high = max(-1.0, difference - half), min(1.0, difference + half)
    p_value = float(ndtr(-difference / se)) if se > 0 else (0.0 if difference > 0 else 1.0)
    return Contrast(difference, low, high, p_value, low > 0, "ppi")


def pearson_r(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> float | None:
    """Pearson's correlation of two equally long sequences; ``None`` if either is constant."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.size != y.size:
        raise ValueError(f"pearson_r needs equal lengths, got {x.size} and {y.size}")
    if x.size < 2:
        return None
    dx, dy = x - x.mean(), y - y.mean()
    denominator = math.sqrt(float(np.sum(dx * dx)) * float(np.sum(dy * dy)))
    return float(np.sum(dx * dy)) / denominator if denominator > 0 else None


def mmrv(sim: Sequence[float] | np.ndarray, real: Sequence[float] | np.ndarray) -> float | None:
    """Mean maximum rank violation (SimplerEnv) between simulated and real rates.

    ``MMRV = (1/N) sum_i max_j |R_i - R_j| * [ (S_i < S_j) != (R_i < R_j) ]`` over ``N``
    compared items (policies, rounds or cells): 0 when the simulator orders them as reality
    does, larger when it swaps items whose real rates are far apart. ``None`` below 2 items.
    """
    s, r = np.asarray(sim, dtype=float), np.asarray(real, dtype=float)
    if s.size != r.size:
        raise ValueError(f"mmrv needs equal lengths, got {s.size} and {r.size}")
    if s.size < 2:
        return None
    violated = (s[:, None] < s[None, :]) != (r[:, None] < r[None, :])
    return float(np.mean(np.max(np.abs(r[:, None] - r[None, :]) * violated, axis=1)))


@dataclass(frozen=True)
class Allocation:
    """Real trials in the region and outside it, and the half-widths they should give.

    Attributes
    ----------
    n_region, n_outside : int
        Trials in each stratum.
    half_width_region, half_width_outside : float
        Expected real-only (Agresti--Coull) half-widths at the planning rates.
    planning_rates : tuple of float
        The rates planned with: the simulated ones, kept inside ``[floor, 1 - floor]``.
    """

    n_region: int
    n_outside: int
    half_width_region: float
    half_width_outside: float
    planning_rates: tuple[float, float]


def _half_width(rate: float, n: int, alpha: float) -> float:
    return _z(alpha) * math.sqrt(rate * (1.0 - rate) / (n + 4.0))


def allocate_trials(
    sim_region: float,
    sim_outside: float,
    *,
    total: int | None = None,
    half_width: float | None = None,
    alpha: float = 0.05,
    floor: float = 0.1,
    min_share: float = 0.25,
) -> Allocation:
    """Size and split the real trials.

    Parameters
    ----------
    sim_region, sim_outside
        Simulated failure rates in the blind spot and outside it; planned with as
        ``min(max(rate, floor), 1 - floor)`` (a real robot seldom fails as rarely as the
        simulator claims, and a rate of 0 would ask for no trials).
    total
        Split this many trials: in proportion to ``sqrt(p (1 - p))`` (Neyman's allocation for
        the difference of the two rates), each stratum getting at least ``min_share``.
    half_width
        Instead, the fewest trials per stratum whose real-only interval half-width is at most
        this at the planning rate. Exactly one of ``total`` and ``half_width`` is given.
    alpha
        One minus the intervals' coverage.
    """
    if (total is None) == (half_width is None):
        raise ValueError("give exactly one of total= and half_width=")
    rates = tuple(min(max(float(r), floor), 1.0 - floor) for r in (sim_region, sim_outside))
    p_in, p_out = rates
    if total is not None:
        if total < 2:
            raise ValueError(f"total must be at least 2 trials, got {total}")
        s_in, s_out = math.sqrt(p_in * (1 - p_in)), math.sqrt(p_out * (1 - p_out))
        share = min(max(s_in / (s_in + s_out), min_share), 1.0 - min_share)
        n_in = min(max(1, round(total * share)), total - 1)
        n_out = total - n_in
    else:
        assert half_width is not None
        if not 0.0 < half_width < 0.5:
            raise ValueError(f"half_width must be in (0, 0.5), got {half_width}")
        n_in, n_out = (
            max(1, math.ceil(_z(alpha) ** 2 * p * (1 - p) / half_width**2) - 4) for p in rates
        )
    return Allocation(
        n_in, n_out, _half_width(p_in, n_in, alpha), _half_width(p_out, n_out, alpha), (p_in, p_out)
    )
