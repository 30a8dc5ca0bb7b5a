"""The ``mixture`` selection: a two-class binomial mixture over cells, gated by a scan test.

Beyond the paper. Every cell is either *background* (failure rate ``p0``) or *blind spot*
(``p1 > p0``), the blind-spot class with prior weight ``pi <= 1/2``. The model is fitted to the
per-cell counts by EM from several starts (the top 1, 2, 4, ... cells by rate as the initial
blind spot), keeping the fit of highest marginal likelihood. A cell is selected when its
posterior probability of the blind-spot class exceeds 1/2, so the number of selected cells
adapts to the data, unlike ``top:M``.

A mixture always finds *some* second class, so the selection is gated: nothing is selected
unless the window scan of docs/method.md §3 (windows up to ``max_window x max_window`` cells,
label permutations with positions fixed) finds an elevated window at level ``alpha``, and
only cells inside the scan's accepted windows are kept. The fit itself must be usable: EM
must converge (log-likelihood change below ``1e-9`` within ``_EM_MAX_ITERATIONS`` steps) and
the two rates must differ by at least ``MIN_GAP``; otherwise nothing is selected and the note
says why. (A gate on the largest LLR over *all* cell sets was tried first: its permutation
maxima are inflated by the noise tail, and it missed a one-cell blind spot at p = 0.8 in 4 of
12 repeats.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.stats.llr import scan_llr
from pytest_pbs.core.stats.selection import ScanResult, scan_counts

BoolGrid = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]

_EPS = 1e-6
_EM_MAX_ITERATIONS = 500
_EM_TOLERANCE = 1e-9
#: Smallest gap ``p1 - p0`` between the two rates for the fit to mean two classes.
MIN_GAP = 0.1


@dataclass(frozen=True)
class MixtureFit:
    """A fitted two-class binomial mixture over cells.

    Attributes
    ----------
    posterior : numpy.ndarray
        Per-cell posterior probability of the blind-spot class (0 for cells without rollouts).
    p0, p1 : float
        Background and blind-spot failure rates (``p1 > p0``).
    weight : float
        Prior weight ``pi`` of the blind-spot class.
    log_likelihood : float
        Marginal log-likelihood of the counts (binomial coefficients omitted).
    converged : bool
        Whether the winning start's EM converged (log-likelihood change below tolerance).
    iterations : int
        EM steps run.
    """

    posterior: FloatArray
    p0: float
    p1: float
    weight: float
    log_likelihood: float
    converged: bool = True
    iterations: int = 0


@dataclass(frozen=True)
class MixtureResult:
    """Outcome of the ``mixture`` selection.

    Attributes
    ----------
    selected : numpy.ndarray
        Boolean ``N x N`` selection (empty when the gate did not pass).
    fit : MixtureFit or None
        The mixture; ``None`` without rollouts or without any rate contrast.
    scan_llr : float
        Largest window LLR (the gate's statistic).
    p_value : float
        The window scan's permutation p-value (1.0 when not computed).
    """

    selected: BoolGrid
    fit: MixtureFit | None
    scan_llr: float
    p_value: float


def fit_mixture(counts: npt.ArrayLike, failures: npt.ArrayLike) -> MixtureFit | None:
    """Fit the two-class mixture by EM from several starts; ``None`` if nothing to fit.

    Starts: the top ``1, 2, 4, ...`` (up to half of the cells with rollouts) cells by observed
    rate as the initial blind-spot class. All starts run EM side by side, with ``pi`` clipped
    to ``[1 / (2 m), 1/2]`` (``m`` cells with rollouts), until every start's log-likelihood
    changes by less than ``1e-9`` or ``_EM_MAX_ITERATIONS`` steps; the fit of highest marginal
    likelihood with ``p1 > p0`` wins (ties: the smaller start), and ``converged`` says whether
    its EM converged.
    """
    n_grid = np.asarray(counts, dtype=np.float64)
    c_grid = np.asarray(failures, dtype=np.float64)
    n = n_grid.ravel()
    c = c_grid.ravel()
    used = n > 0
    m = int(used.sum())
    if m < 2 or c[used].sum() == 0 or c[used].sum() == n[used].sum():
        return None
    nu, cu = n[used], c[used]
    sizes, resp = _starts(nu, cu)
    min_weight = 1.0 / (2 * m)
    loglik: FloatArray = np.full(len(sizes), -np.inf)
    previous: FloatArray = np.full(len(sizes), -np.inf)
    change: FloatArray = np.full(len(sizes), np.inf)
    step = 0
    for step in range(_EM_MAX_ITERATIONS + 1):
        # M step (from the starting memberships on step 0), then E step.
        weight = np.clip(resp.mean(axis=1), min_weight, 0.5)
        p1 = np.clip((resp @ cu) / np.maximum(resp @ nu, _EPS), _EPS, 1 - _EPS)
        p0 = np.clip(((1 - resp) @ cu) / np.maximum((1 - resp) @ nu, _EPS), _EPS, 1 - _EPS)
        if step == 0:
            weight = np.asarray(sizes, dtype=np.float64) / m
        resp, loglik = _e_step(nu, cu, p0, p1, weight)
        if step > 0:
            change = np.abs(loglik - previous)
            if (change < _EM_TOLERANCE * np.maximum(1.0, np.abs(loglik))).all():
                break
        previous = loglik
    valid = p1 > p0
    if not valid.any():
        return None
    best = int(np.argmax(np.where(valid, loglik, -np.inf)))
    posterior = np.zeros(n.size)
    posterior[used] = resp[best]
    return MixtureFit(
        posterior.reshape(n_grid.shape),
        float(p0[best]),
        float(p1[best]),
        float(weight[best]),
        float(loglik[best]),
        converged=bool(change[best] < _EM_TOLERANCE * max(1.0, abs(float(loglik[best])))),
        iterations=step,
    )


def _starts(nu: FloatArray, cu: FloatArray) -> tuple[list[int], FloatArray]:
    """EM's starting memberships, one row per start: the top ``1, 2, 4, ...`` cells by rate
    (up to half of the cells) in the blind-spot class."""
    m = nu.size
    order = np.argsort(-(cu / nu), kind="stable")
    sizes = [1 << i for i in range(max(1, m // 2).bit_length())]
    member = np.zeros((len(sizes), m))
    for row, size in enumerate(sizes):
        member[row, order[:size]] = 1.0
    return sizes, member


def _e_step(
    nu: FloatArray, cu: FloatArray, p0: FloatArray, p1: FloatArray, weight: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Each start's posterior memberships and marginal log-likelihood under its rates."""
    l1 = cu * np.log(p1)[:, None] + (nu - cu) * np.log1p(-p1)[:, None]
    l1 = l1 + np.log(weight)[:, None]
    l0 = cu * np.log(p0)[:, None] + (nu - cu) * np.log1p(-p0)[:, None]
    l0 = l0 + np.log1p(-weight)[:, None]
    from scipy.special import expit  # scipy on use, not at plugin load

    return expit(l1 - l0), np.logaddexp(l1, l0).sum(axis=1)


def mixture_selection(
    counts: npt.ArrayLike, failures: npt.ArrayLike, scan: ScanResult
) -> tuple[BoolGrid, str | None]:
    """Cells of blind-spot posterior > 1/2, gated by ``scan``; a note when nothing is kept.

    Kept: cells with posterior > 1/2 that lie in one of the scan's accepted windows, when the
    scan is significant (``p_value <= alpha`` with permutations), the fit converged and
    ``p1 - p0 >= MIN_GAP``.
    """
    n_grid = np.asarray(counts, dtype=np.int64)
    empty = np.zeros(n_grid.shape, dtype=bool)
    if scan.permutations == 0 or scan.p_value > scan.alpha:
        return empty, None
    fit = fit_mixture(n_grid, failures)
    if fit is None:
        return empty, "mixture: no rate contrast to fit"
    if not fit.converged:
        return empty, f"mixture: EM did not converge in {fit.iterations} steps; nothing selected"
    if fit.p1 - fit.p0 < MIN_GAP:
        return empty, (
            f"mixture: the two rates {fit.p0:.3f} and {fit.p1:.3f} differ by less than "
            f"{MIN_GAP:g}; nothing selected"
        )
    return np.asarray(fit.posterior > 0.5) & scan.selected, None


def max_set_llr(
    counts: npt.ArrayLike, failures: npt.ArrayLike
) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """Largest scan LLR over all cell sets, for each row of ``(R, m)`` counts and failures.

    For Bernoulli cells the maximising set is a prefix of the cells sorted by rate, so the
    maximum over the ``m`` prefixes is the maximum over all ``2^m`` sets. Returns the ``(R,)``
    maxima and the ``(R,)`` prefix lengths attaining them.
    """
    n = np.atleast_2d(np.asarray(counts, dtype=np.float64))
    c = np.atleast_2d(np.asarray(failures, dtype=np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        rates = np.where(n > 0, c / np.where(n > 0, n, 1.0), -1.0)
    order = np.argsort(-rates, axis=-1, kind="stable")
    c_cum = np.cumsum(np.take_along_axis(c, order, axis=-1), axis=-1)
    n_cum = np.cumsum(np.take_along_axis(n, order, axis=-1), axis=-1)
    llr = scan_llr(c_cum, n_cum, c_cum[:, -1:], n_cum[:, -1:])
    return llr.max(axis=1), llr.argmax(axis=1) + 1


def select_mixture(
    counts: npt.ArrayLike,
    failures: npt.ArrayLike,
    *,
    permutations: int = 199,
    alpha: float = 0.05,
    max_window: int = 3,
    rng: np.random.Generator | None = None,
) -> MixtureResult:
    """The ``mixture`` selection on per-cell counts.

    Parameters
    ----------
    counts, failures
        ``N x N`` rollouts and failures per cell.
    permutations
        Label permutations of the window-scan gate; 0 selects nothing (no evidence).
    alpha
        The gate passes when the scan p-value is ``<= alpha``.
    max_window
        Largest window side of the gate's scan.
    rng
        Source of the permutations (``numpy.random.default_rng(0)`` if ``None``).

    Returns
    -------
    MixtureResult
        Cells with blind-spot posterior > 1/2 inside the scan's accepted windows, if the gate
        passed (see :func:`mixture_selection`).
    """
    n_grid = np.asarray(counts, dtype=np.int64)
    c_grid = np.asarray(failures, dtype=np.int64)
    fit = fit_mixture(n_grid, c_grid)
    if fit is None:
        return MixtureResult(np.zeros(n_grid.shape, dtype=bool), None, 0.0, 1.0)
    scan = scan_counts(
        n_grid,
        c_grid,
        max_window=max_window,
        permutations=permutations,
        alpha=alpha,
        rng=rng if rng is not None else np.random.default_rng(0),
    )
    selected, _ = mixture_selection(n_grid, c_grid, scan)
    return MixtureResult(selected, fit, scan.max_llr, scan.p_value)
