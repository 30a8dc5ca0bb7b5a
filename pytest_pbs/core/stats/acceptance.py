"""Early acceptance (PASS) of ``--pbs-early-stop`` as a test of the blind-spot alternatives.

The alternatives, exactly: for one square shape ``s x s`` of the family (sides ``1 .. W``,
below the grid's side), a blind spot occupies one ``s x s`` window ``w`` drawn uniformly among
the grid's windows of that shape; every cell outside ``w`` fails with one probability ``p``
(any value) and every cell of ``w`` with a probability ``q >= min(1, p + delta_s)``, rollouts
independent (``delta_1 = 0.5`` for a single cell, ``0.3`` for larger squares, by default).

Conditioning removes the nuisance rates: given a stage's failure total ``T_i``, the window's
failures follow Fisher's noncentral hypergeometric law with odds ratio ``exp(lambda)``,
``lambda = logit q - logit p``, free of ``p``; under the flat field, the central one. For
window ``w`` the conditional log likelihood ratio of ``lambda`` against ``0`` over stages
``1..j`` is ``l_w(lambda) = lambda S_w - A_w(lambda)`` with ``S_w`` the window's failures and
``A_w(lambda) = sum_i log E_0[exp(lambda X_i)]`` (``X_i`` the central hypergeometric count),
concave in ``lambda``. A spot ``+delta`` above ``p`` has ``lambda >= logit(p + delta) -
logit(p)``; the look bounds ``p`` (:func:`rate_interval`, at level ``beta_I`` over all looks)
and takes the least rise over the bounds, ``lambda_s`` (:func:`least_logit_rise`). The
window's profile ``r_w = sup_{lambda >= lambda_s} l_w(lambda)`` is bounded from above
(:func:`profile_upper_bound`), the shape's statistic is ``L_s = log mean_w exp(r_w)`` and the
acceptance statistic is ``max_s L_s``; the run may pass when it is below ``ln beta_V``.

Why it holds: for the true shape, a uniformly drawn window and the true ``lambda``, the mean
over ``w`` of ``exp(l_w(lambda))`` is the likelihood ratio of the alternative against the flat
field given the stage totals (the cells inside and outside a window are exchangeable given its
total, under both), so its inverse is a nonnegative martingale with mean 1 under that
alternative. While the bounds hold ``p``, ``lambda >= lambda_s`` and ``exp(-max_s L_s)`` is at
most that inverse, so by Ville's inequality it reaches ``1 / beta_V`` at some look with
probability at most ``beta_V``; the bounds miss ``p`` at some look with probability at most
``beta_I``. A blind spot of the family thus passes early with probability at most
``beta = beta_V + beta_I``, whatever the number of looks and the stopping look. The bound is an
average over the spot's position; other shapes (rectangles, rings) are not covered.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.special import gammaln, logsumexp

from pytest_pbs.core.stats.selection import block_sums, summed_area

#: Default additive rise of a single-cell blind spot in the acceptance family.
DEFAULT_CELL_RISE = 0.5
#: Share of beta spent on the background-rate bounds (the rest, ``beta_V``, on Ville's bound).
INTERVAL_SHARE = 0.25
#: Span of the logit grid above ``lambda_s`` on which the profile is bounded.
_SPAN = 16.0
#: Points of that grid (the concave upper bound is within about ``h^2 A'' / 8`` of the sup).
_POINTS = 161
#: Maps handled per block (bounded memory).
_BLOCK = 64


def logit_rise(delta: float) -> float:
    """``2 logit((1 + delta) / 2)``: the smallest log odds ratio of a ``+delta`` blind spot.

    ``logit(p + delta) - logit(p)`` over ``0 < p < 1 - delta`` is smallest at
    ``p = (1 - delta) / 2``; a spot capped at rate 1 has an infinite logit rise.
    """
    if not 0 < delta < 1:
        raise ValueError(f"a rise must lie in (0, 1), got {delta!r}")
    half = (1.0 + delta) / 2.0
    return 2.0 * math.log(half / (1.0 - half))


def ville_beta(beta: float) -> float:
    """``beta_V``: the part of ``beta`` the acceptance boundary ``ln beta_V`` spends."""
    return beta * (1.0 - INTERVAL_SHARE)


def interval_level(beta: float, looks: int) -> float:
    """Per-side, per-look level of the background bounds: ``beta_I`` split over both sides of
    the ``looks - 1`` looks that may accept."""
    return beta * INTERVAL_SHARE / (2.0 * max(looks - 1, 1))


def design_shapes(
    n: int, max_window: int, rise: float, cell_rise: float
) -> list[tuple[int, float]]:
    """``[(side, delta), ...]``: the squares of the acceptance family on an ``n x n`` grid.

    Sides ``1 .. min(W, n - 1)`` (a window covering the whole grid is no positional blind
    spot); side 1 uses ``cell_rise``, larger sides ``rise``; a rise of 0 leaves those out.
    """
    shapes = []
    for side in range(1, min(max_window, n - 1) + 1):
        delta = cell_rise if side == 1 else rise
        if delta > 0:
            shapes.append((side, delta))
    return shapes


def _kl(p: npt.NDArray[np.float64], q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    from scipy.special import xlogy

    q = np.clip(q, 1e-300, 1 - 1e-16)
    return np.asarray(xlogy(p, p / q) + xlogy(1 - p, (1 - p) / (1 - q)), dtype=np.float64)


def rate_interval(
    rollouts: npt.NDArray[np.float64], failures: npt.NDArray[np.float64], level: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Chernoff bounds of the mean failure probability of independent rollouts.

    ``[lo, hi]`` with ``N KL(c / N || q) = ln(1 / level)`` on either side: each side misses the
    mean of the rollouts' probabilities with probability at most ``level`` (Chernoff-Hoeffding,
    for independent rollouts of any, unequal, probabilities).
    """
    n = np.maximum(np.asarray(rollouts, dtype=np.float64), 1.0)
    rate = np.asarray(failures, dtype=np.float64) / n
    bound = math.log(1.0 / level) / n
    lo, hi = np.zeros_like(rate), rate.copy()
    up_lo, up_hi = rate.copy(), np.ones_like(rate)
    for _ in range(60):
        mid = (lo + hi) / 2
        inside = _kl(rate, mid) <= bound
        hi, lo = np.where(inside, mid, hi), np.where(inside, lo, mid)
        mid = (up_lo + up_hi) / 2
        inside = _kl(rate, mid) <= bound
        up_lo, up_hi = np.where(inside, mid, up_lo), np.where(inside, up_hi, mid)
    return lo, up_hi


def least_logit_rise(
    delta: float, lo: npt.NDArray[np.float64], hi: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """``min logit(p + delta) - logit(p)`` over background rates ``p`` in ``[lo, hi]``.

    The rise is quasi-convex in ``p`` with its minimum ``2 logit((1 + delta) / 2)`` at
    ``p = (1 - delta) / 2`` (:func:`logit_rise`), so the minimum over an interval sits at that
    point clipped to it; a spot capped at rate 1 (``p >= 1 - delta``) rises without bound.
    """
    p = np.clip((1.0 - delta) / 2.0, lo, hi)
    q = p + delta
    with np.errstate(divide="ignore", invalid="ignore"):
        rise = np.log(q / (1 - q)) - np.log(np.maximum(p, 1e-300) / (1 - p))
    return np.asarray(np.where(q >= 1.0, np.inf, rise), dtype=np.float64)


def _log_hypergeometric(
    n_in: npt.NDArray[np.float64], n_out: npt.NDArray[np.float64], total: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``log P(X = x)`` of the central hypergeometric law (``x = 0 .. max n_in``, ``-inf`` off
    its support) for broadcast arrays of window size, outside size and failure total."""
    x = np.arange(int(n_in.max()) + 1, dtype=np.float64)
    n_in, n_out, total = n_in[..., None], n_out[..., None], total[..., None]
    feasible = (x <= n_in) & (x <= total) & (total - x <= n_out)
    with np.errstate(invalid="ignore"):
        log_p = (
            gammaln(n_in + 1)
            - gammaln(x + 1)
            - gammaln(np.maximum(n_in - x, 0) + 1)
            + gammaln(n_out + 1)
            - gammaln(np.maximum(total - x, 0) + 1)
            - gammaln(np.maximum(n_out - total + x, 0) + 1)
            - gammaln(n_in + n_out + 1)
            + gammaln(total + 1)
            + gammaln(n_in + n_out - total + 1)
        )
    return x, np.where(feasible, log_p, -np.inf)


def _take(values: npt.NDArray[np.float64], index: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    """``values[m, v, index[m, v]]``."""
    return np.asarray(np.take_along_axis(values, index[..., None], axis=2)[..., 0])


def profile_upper_bound(
    sums: npt.NDArray[np.float64],
    log_p0: npt.NDArray[np.float64],
    x: npt.NDArray[np.float64],
    lam0: npt.NDArray[np.float64] | float,
) -> npt.NDArray[np.float64]:
    """An upper bound of ``sup_{lambda >= lam0} lambda S - A(lambda)`` for each ``S``.

    Parameters
    ----------
    sums
        ``(M, V)`` window failures ``S`` (``V`` windows sharing one law per map).
    log_p0
        ``(M, J, X)`` central hypergeometric log pmf of each stage's window count.
    x
        ``(X,)`` the counts the pmf is over.
    lam0
        The smallest log odds ratio of the family, one per map (or one for all).

    Returns
    -------
    numpy.ndarray
        ``(M, V)``. On the grid ``lam0 + [0, 16]`` the concave function lies under its tangents,
        so between the two grid points that bracket its maximum the tangents' crossing bounds
        it; beyond the grid, ``A(lambda) >= lambda S_max + log P_0(X = x_max)`` bounds it (the
        limit itself when ``S = S_max``). Exact up to rounding, never below the sup.
    """
    grid = np.broadcast_to(np.asarray(lam0, dtype=np.float64), (log_p0.shape[0],))[:, None]
    grid = grid + np.linspace(0.0, _SPAN, _POINTS)[None, :]  # (M, G)
    terms = log_p0[..., None] + x[None, None, :, None] * grid[:, None, None, :]  # (M, J, X, G)
    a_stage = logsumexp(terms, axis=2)  # (M, J, G)
    weights = np.exp(terms - a_stage[:, :, None, :])
    a = a_stage.sum(axis=1)  # (M, G)
    slope = (weights * x[None, None, :, None]).sum(axis=2).sum(axis=1)  # A'(grid), increasing
    top = np.where(np.isfinite(log_p0), x, 0.0).max(axis=2)  # (M, J) largest feasible count
    s_max = top.sum(axis=1)[:, None]
    log_top = np.take_along_axis(log_p0, top[..., None].astype(np.int64), axis=2)[..., 0]
    s = sums[..., None]  # (M, V, 1)
    value = s * grid[:, None, :] - a[:, None, :]  # f on the grid
    gradient = s - slope[:, None, :]  # f' on the grid, decreasing
    after = np.clip((gradient > 0).sum(axis=2), 1, _POINTS - 1)  # first index with f' <= 0
    lo, hi = after - 1, after
    f_a, g_a = _take(value, lo), _take(gradient, lo)
    f_b, g_b = _take(value, hi), _take(gradient, hi)
    l_a = np.take_along_axis(grid, lo, axis=1)
    l_b = np.take_along_axis(grid, hi, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = (f_b - f_a + g_a * l_a - g_b * l_b) / (g_a - g_b)
    bracket = np.where(g_a - g_b > 1e-12, f_a + g_a * (np.clip(cross, l_a, l_b) - l_a), f_a)
    bound = np.where(gradient[..., 0] <= 0, value[..., 0], bracket)
    beyond = gradient[..., -1] > 0
    tail = np.where(
        sums >= s_max - 1e-9,
        -log_top.sum(axis=1)[:, None],
        grid[:, -1:] * (sums - s_max) - log_top.sum(axis=1)[:, None],
    )
    return np.where(beyond, np.maximum(value[..., -1], tail), np.maximum(bound, value[..., 0]))


def _shape_statistic(
    stage_counts: npt.NDArray[np.int64],
    failures: npt.NDArray[np.int64],
    side: int,
    lam0: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """``L_s = log mean_w exp(r_w)`` of one square shape for each map (``(M,)``)."""
    m, j = failures.shape[:2]
    n_w = np.stack([block_sums(summed_area(c), side, side) for c in stage_counts]).reshape(j, -1)
    totals_n = stage_counts.reshape(j, -1).sum(axis=1).astype(np.float64)
    totals_c = failures.reshape(m, j, -1).sum(axis=2).astype(np.float64)
    window_failures = [block_sums(summed_area(f), side, side) for f in failures.sum(axis=1)]
    s_w: npt.NDArray[np.float64] = np.asarray(np.stack(window_failures), dtype=np.float64)
    s_w = s_w.reshape(m, -1)
    signatures, group = np.unique(n_w.T, axis=0, return_inverse=True)
    group = np.asarray(group).reshape(-1)
    profile = np.empty(s_w.shape)
    for g, signature in enumerate(signatures):
        members = group == g
        sizes = signature.astype(np.float64)[None, :].repeat(m, axis=0)
        x, log_p0 = _log_hypergeometric(sizes, totals_n[None, :] - sizes, totals_c)
        # a spot capped at rate 1 has an infinite rise: the bound over [50, inf) covers it
        bound = profile_upper_bound(s_w[:, members], log_p0, x, np.minimum(lam0, 50.0))
        profile[:, members] = bound
    return _log_mean_exp(profile)


def _log_mean_exp(values: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    top = values.max(axis=1, keepdims=True)
    safe = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        out = safe[:, 0] + np.log(np.exp(values - safe).mean(axis=1))
    return np.asarray(out, dtype=np.float64)


def acceptance_llr(
    stage_counts: Sequence[npt.ArrayLike] | npt.NDArray[np.int64],
    stage_failures: npt.ArrayLike,
    shapes: Sequence[tuple[int, float]],
    interval_level: float,
) -> npt.NDArray[np.float64]:
    """The acceptance statistic ``max_s log mean_w exp(r_w)`` of each failure history.

    Parameters
    ----------
    stage_counts
        ``(J, n, n)`` rollouts of each stage so far, shared by every map.
    stage_failures
        ``(M, J, n, n)`` failures of each stage of ``M`` histories (``(J, n, n)``: one).
    shapes
        ``(side, delta)`` of the family (:func:`design_shapes`).
    interval_level
        Per-side level of this look's bounds on the background rate (:func:`rate_interval`).

    Returns
    -------
    numpy.ndarray
        ``(M,)``. Small values speak against every blind spot of the family: the run may
        pass when it is below ``ln beta_V``.

    Notes
    -----
    The smallest logit rise of shape ``s`` is :func:`least_logit_rise` over the background
    rates the look's bounds allow: ``[lo - share_s, hi]``, ``[lo, hi]`` the bounds of the mean
    rate of all rollouts so far (which a blind spot raises by at most ``share_s``, the largest
    share of the rollouts one window of the shape holds).
    """
    counts = np.asarray(stage_counts, dtype=np.int64)
    failures = np.asarray(stage_failures, dtype=np.int64)
    if failures.ndim == 3:
        failures = failures[None]
    result = np.full(failures.shape[0], -np.inf)
    if counts.sum() == 0:
        return np.zeros(failures.shape[0])
    n_total = float(counts.sum())
    lo, hi = rate_interval(
        np.full(failures.shape[0], n_total),
        failures.reshape(failures.shape[0], -1).sum(axis=1).astype(np.float64),
        interval_level,
    )
    for side, delta in shapes:
        share = float(block_sums(summed_area(counts.sum(axis=0)), side, side).max()) / n_total
        lam0 = least_logit_rise(delta, np.maximum(lo - share, 0.0), hi)
        for start in range(0, failures.shape[0], _BLOCK):
            block = slice(start, start + _BLOCK)
            value = _shape_statistic(counts, failures[block], side, lam0[block])
            result[block] = np.maximum(result[block], value)
    return result
