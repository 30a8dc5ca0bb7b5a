"""How much a blind-spot map moves between retrained checkpoints: a random-effect model fitted
to a *family* of maps (the same recipe trained with several seeds), and the null draws of a
candidate that is one more retrain.

Model, for checkpoint ``j`` and cell ``i`` (``K`` rollouts, failures binomial)::

    logit p_ij = mu_i + a_j + b_ij,    a_j ~ N(0, sigma_a^2),
    b_j ~ N(0, tau^2 exp(-d(i, k) / ell))   (a Gaussian field over the grid)

``mu`` is the recipe's map, ``a_j`` how much the whole checkpoint fails more or less, ``b_j``
where its blind spot's edge lies (neighbouring cells move together: a retrain's window sums
vary more than its cells, measured on the bundled recipe's retrains). Fitted by moments:
``mu_i`` from the pooled rate (half a failure added), ``a_j`` so that each map's expected
failures equal its own, and ``tau^2, ell`` from the *dispersion* of each window shape, the
Pearson ratio of the family's window counts around their expectation to binomial noise. The
null law of any statistic of a candidate is drawn by simulating a family and a candidate from
the fitted model and fitting again (:func:`simulate_family`): a parametric bootstrap, so the
uncertainty of a fit from a few checkpoints is in it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.stats.selection import block_sums, summed_area

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Window shapes whose dispersion the fit matches (and the family gate scans).
SHAPES = ((1, 1), (1, 2), (2, 1), (2, 2), (2, 3), (3, 2), (3, 3))
#: Correlation ranges ``ell`` (cells) tried by the fit; 0 = independent cells.
RANGES = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0)


def _expit(x: FloatArray) -> FloatArray:
    return np.asarray(1.0 / (1.0 + np.exp(-x)), dtype=np.float64)


def _logit(p: FloatArray) -> FloatArray:
    return np.asarray(np.log(p) - np.log1p(-p), dtype=np.float64)


def pooled_logit(n: FloatArray, c: FloatArray) -> FloatArray:
    """``mu_i`` from runs ``(..., J, cells)``: the logit of ``(sum c + 1/2) / (sum n + 1)``."""
    return _logit((c.sum(axis=-2) + 0.5) / (n.sum(axis=-2) + 1.0))


def checkpoint_effects(n: FloatArray, c: FloatArray, mu: FloatArray, steps: int = 30) -> FloatArray:
    """``a_j`` with ``sum_i n_ij expit(mu_i + a_j) = sum_i c_ij`` (Newton, vectorised).

    ``n, c`` are ``(..., J, cells)``, ``mu`` is ``(..., cells)``; a map without failures (or
    without successes) gets the bound -12 (or 12).
    """
    a = np.zeros(n.shape[:-1])
    target = c.sum(axis=-1)
    for _ in range(steps):
        p = _expit(mu[..., None, :] + a[..., None])
        value = (n * p).sum(axis=-1) - target
        slope = (n * p * (1 - p)).sum(axis=-1)
        a = np.clip(a - value / np.maximum(slope, 1e-9), -12.0, 12.0)
    return a


def window_sums(values: FloatArray, side: int, h: int, w: int) -> FloatArray:
    """Sums over every ``h x w`` window of ``(..., side * side)`` cell values, ``(...,
    windows)``."""
    grid = values.reshape(*values.shape[:-1], side, side)
    out = block_sums(summed_area(grid, np.float64), h, w)
    return out.reshape(*out.shape[:-2], -1)


@dataclass(frozen=True)
class FamilyFit:
    """The fitted map of a family and its variation.

    Attributes
    ----------
    mu : numpy.ndarray
        ``(..., cells)`` logit of the recipe's failure rate per cell.
    effects : numpy.ndarray
        ``(..., J)`` each checkpoint's ``a_j``.
    dispersion : numpy.ndarray
        ``(..., len(SHAPES))`` Pearson dispersion of each window shape (1 = binomial noise).
    """

    mu: FloatArray
    effects: FloatArray
    dispersion: FloatArray


def fit_family(n: FloatArray, c: FloatArray, side: int, live: npt.NDArray[np.bool_]) -> FamilyFit:
    """Fit ``mu``, ``a`` and the window dispersions to runs ``(..., J, side * side)``.

    ``live`` marks the cells every run has (a window holding another cell is not used).
    """
    n = np.where(live, n, 0.0)
    c = np.where(live, c, 0.0)
    mu = pooled_logit(n, c)
    a = checkpoint_effects(n, c, mu)
    p = _expit(mu[..., None, :] + a[..., None])
    runs = n.shape[-2]
    dispersion = []
    for h, w in SHAPES:
        if h > side or w > side:
            dispersion.append(np.ones(n.shape[:-2]))
            continue
        full = window_sums(live.astype(np.float64), side, h, w) == h * w
        expected = window_sums(n * p, side, h, w)
        variance = window_sums(n * p * (1 - p), side, h, w)
        observed = window_sums(c, side, h, w)
        ratio = np.where(full, (observed - expected) ** 2 / np.maximum(variance, 1e-9), 0.0)
        count = max(int(full.sum()), 1) * max(runs - 1, 1)
        dispersion.append(np.maximum(ratio.sum(axis=(-2, -1)) / count, 1.0))
    return FamilyFit(mu, a, np.stack(dispersion, axis=-1))


@dataclass(frozen=True)
class RetrainModel:
    """The generative model a family's fit implies (module docstring).

    Attributes
    ----------
    mu : numpy.ndarray
        ``(cells,)`` logit map.
    sigma_a : float
        Spread of the checkpoints' effects.
    tau, ell : float
        Scale and range (cells) of the field of each checkpoint's cell effects.
    """

    mu: FloatArray
    sigma_a: float
    tau: float
    ell: float


def _implied_excess(
    mu: FloatArray, n: float, side: int, live: npt.NDArray[np.bool_], ell: float
) -> FloatArray:
    """Per shape, the mean over windows of ``(D - 1) / tau^2`` the field of range ``ell``
    implies (delta method: ``Var sum c ~ sum n p q + tau^2 sum_ik w_i w_k rho_ik``)."""
    weight = np.where(live, n * _expit(mu) * (1 - _expit(mu)), 0.0).reshape(side, side)
    rows, cols = np.divmod(np.arange(side * side), side)
    out = []
    for h, w in SHAPES:
        values = []
        for r in range(side - h + 1):
            for col in range(side - w + 1):
                block = weight[r : r + h, col : col + w].ravel()
                if block.sum() <= 0 or not live.reshape(side, side)[r : r + h, col : col + w].all():
                    continue
                rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
                d = np.hypot(
                    rr.ravel()[:, None] - rr.ravel()[None], cc.ravel()[:, None] - cc.ravel()[None]
                )
                rho = np.exp(-d / ell) if ell > 0 else (d == 0).astype(np.float64)
                values.append(float(block @ rho @ block) / float(block.sum()))
        out.append(np.mean(values) if values else 0.0)
    del rows, cols
    return np.asarray(out)


def fit_model(fit: FamilyFit, n: float, side: int, live: npt.NDArray[np.bool_]) -> RetrainModel:
    """The model whose window dispersions are closest to the fit's (least squares over the
    shapes; ``tau^2`` in closed form for each range of :data:`RANGES`)."""
    excess = np.asarray(fit.dispersion) - 1.0
    best: tuple[float, float, float] | None = None
    for ell in RANGES:
        g = _implied_excess(fit.mu, n, side, live, ell)
        tau2 = max(float(g @ excess) / max(float(g @ g), 1e-12), 0.0)
        loss = float(((excess - tau2 * g) ** 2).sum())
        if best is None or loss < best[0] - 1e-12:
            best = (loss, tau2, ell)
    assert best is not None
    sigma_a = float(np.std(fit.effects, ddof=1)) if fit.effects.size > 1 else 0.0
    return RetrainModel(np.asarray(fit.mu), sigma_a, float(np.sqrt(best[1])), best[2])


def _field_factor(side: int, tau: float, ell: float) -> FloatArray:
    rows, cols = np.divmod(np.arange(side * side), side)
    d = np.hypot(rows[:, None] - rows[None], cols[:, None] - cols[None])
    rho = np.exp(-d / ell) if ell > 0 else np.eye(side * side)
    values, vectors = np.linalg.eigh(tau * tau * rho)
    return np.asarray(vectors * np.sqrt(np.clip(values, 0.0, None)), dtype=np.float64)


def simulate_family(
    model: RetrainModel,
    n: FloatArray,
    side: int,
    replicates: int,
    rng: np.random.Generator,
) -> IntArray:
    """``replicates`` draws of every run's failures ``(replicates, runs, cells)`` from the
    model, each run with its own checkpoint effect and field; ``n`` is ``(runs, cells)``."""
    runs, cells = n.shape
    factor = _field_factor(side, model.tau, model.ell)
    field = rng.standard_normal((replicates, runs, cells)) @ factor.T
    shift = model.sigma_a * rng.standard_normal((replicates, runs, 1))
    p = _expit(model.mu[None, None] + shift + field)
    return np.asarray(rng.binomial(n.astype(np.int64)[None], p), dtype=np.int64)
