"""Does a factor change the failure rate, and does its effect depend on the position?

Data: an ``S x L`` table of rollouts ``n`` and failures ``f`` -- one row per *stratum* (a grid
cell, crossed with the levels of the test's other factors), one column per level of the factor
under test. Three nested binomial-logit models (docs/statistics.md, "Factor effects"):

* ``strata``:   ``logit p_sl = a_s``            (the factor does nothing),
* ``additive``: ``logit p_sl = a_s + b_l``      (the same log-odds shift in every stratum),
* ``saturated``: ``logit p_sl = a_sl``          (a shift of its own per stratum).

Likelihood-ratio statistics (deviance differences): ``any = D(strata) - D(saturated)`` (the
factor changes the failure rate somewhere), ``main = D(strata) - D(additive)`` and
``interaction = D(additive) - D(saturated)``, so ``any = main + interaction``. ``any`` and
``main`` get stratified permutation p-values (level labels shuffled among the rollouts of each
stratum, i.e. the failures of a stratum redrawn multivariate-hypergeometrically over its levels:
exact under "no effect", whatever the strata's rates). ``interaction`` gets an *exact
conditional* test: under the additive model the row and the column failure totals are
sufficient for the nuisance parameters ``a_s`` and ``b_l``, so given both margins a table has
probability proportional to ``prod_sl C(n_sl, f_sl)``, free of every parameter. Tables with
those margins are drawn by a Markov chain of Diaconis-Sturmfels basic moves (a random 2 x 2
sub-table redrawn from its exact conditional law, a heat-bath step), and the p-value is made
exact by Besag and Clifford's parallel scheme (:func:`margin_tables`). The chi-square p-values
are given beside them.

Strata with no failure or no success carry no information about the factor (their rows add
zero to every statistic) and are dropped first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import stats

__all__ = [
    "FactorTest",
    "additive_deviance",
    "conditional_draw",
    "factor_test",
    "margin_tables",
    "strata_deviance",
]

#: Linear predictors are clipped to this magnitude (a level with no failure drifts to -inf).
_ETA_LIMIT = 30.0
_TINY = 1e-300


def _xlogy(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.where(x > 0, x * np.log(np.maximum(y, _TINY)), 0.0)


def _loglik_saturated(n: np.ndarray, f: np.ndarray) -> float:
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(n > 0, f / np.maximum(n, 1), 0.0)
    return float((_xlogy(f, p) + _xlogy(n - f, 1.0 - p)).sum())


def _loglik(n: np.ndarray, f: np.ndarray, p: np.ndarray) -> float:
    return float((_xlogy(f, p) + _xlogy(n - f, 1.0 - p)).sum())


def strata_deviance(n: npt.ArrayLike, f: npt.ArrayLike) -> float:
    """Deviance of the ``strata`` model (one rate per row) against the saturated one."""
    n_, f_ = np.asarray(n, dtype=float), np.asarray(f, dtype=float)
    rows_n, rows_f = n_.sum(axis=1, keepdims=True), f_.sum(axis=1, keepdims=True)
    p = np.broadcast_to(rows_f / np.maximum(rows_n, 1.0), n_.shape)
    return max(0.0, 2.0 * (_loglik_saturated(n_, f_) - _loglik(n_, f_, p)))


def additive_deviance(
    n: npt.ArrayLike, f: npt.ArrayLike, *, max_iter: int = 100, tol: float = 1e-10
) -> tuple[float, np.ndarray]:
    """Fit the ``additive`` model by Newton's method; its deviance and fitted rates.

    The Hessian's block structure (a diagonal block per set of terms) is solved through the
    Schur complement of the stratum block, so a step costs ``O(S L^2)``. Steps are halved
    until the likelihood does not fall; a level whose estimate drifts to infinity (separation)
    leaves the deviance converging to its limit.

    Parameters
    ----------
    n, f
        ``S x L`` rollouts and failures (rows: strata, columns: levels).
    max_iter, tol
        Iteration limit and convergence tolerance on the deviance.

    Returns
    -------
    deviance : float
        ``D(additive)`` against the saturated model.
    fitted : ndarray
        ``S x L`` fitted failure rates.
    """
    n_, f_ = np.asarray(n, dtype=float), np.asarray(f, dtype=float)
    levels = n_.shape[1]
    rows_n = n_.sum(axis=1)
    a = np.log((f_.sum(axis=1) + 0.5) / (rows_n - f_.sum(axis=1) + 0.5))
    b = np.zeros(levels)  # b[0] stays 0 (reference level)
    sat = _loglik_saturated(n_, f_)

    def rates(a_: np.ndarray, b_: np.ndarray) -> np.ndarray:
        eta = np.clip(a_[:, None] + b_[None, :], -_ETA_LIMIT, _ETA_LIMIT)
        return 1.0 / (1.0 + np.exp(-eta))

    p = rates(a, b)
    ll = _loglik(n_, f_, p)
    for _ in range(max_iter):
        step_a, step_b = _newton_step(n_, f_, p)
        scale = 1.0
        while True:
            a_new = a + scale * step_a
            b_new = b.copy()
            b_new[1:] += scale * step_b
            p_new = rates(a_new, b_new)
            ll_new = _loglik(n_, f_, p_new)
            if ll_new >= ll - 1e-12 or scale < 1e-6:
                break
            scale /= 2.0
        done = abs(ll_new - ll) < tol
        a, b, p, ll = a_new, b_new, p_new, max(ll_new, ll)
        if done:
            break
    return max(0.0, 2.0 * (sat - ll)), p


def _newton_step(n: np.ndarray, f: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The additive model's Newton step (strata, levels 1..L-1) at fitted rates ``p``, the
    level block solved through the Schur complement of the diagonal stratum block."""
    levels = n.shape[1]
    resid = f - n * p
    w = n * p * (1.0 - p) + 1e-12
    g_a, g_b = resid.sum(axis=1), resid.sum(axis=0)[1:]
    d_a, d_b = w.sum(axis=1) + 1e-9, w.sum(axis=0)[1:] + 1e-9
    c = w[:, 1:]  # S x (L-1): cross second derivatives
    schur = np.diag(d_b) - c.T @ (c / d_a[:, None])
    rhs = g_b - c.T @ (g_a / d_a)
    try:
        step_b = np.linalg.solve(schur + 1e-9 * np.eye(levels - 1), rhs)
    except np.linalg.LinAlgError:
        step_b = np.zeros(levels - 1)
    return (g_a - c @ step_b) / d_a, step_b


def _informative(n: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows_n, rows_f = n.sum(axis=1), f.sum(axis=1)
    keep = (rows_f > 0) & (rows_f < rows_n)
    return n[keep], f[keep]


@dataclass(frozen=True)
class FactorTest:
    """The three likelihood-ratio tests of one factor (see the module docstring).

    Attributes
    ----------
    any_lr, main_lr, interaction_lr : float
        Deviance differences ``D(strata) - D(saturated)``, ``D(strata) - D(additive)`` and
        ``D(additive) - D(saturated)``.
    any_df, main_df, interaction_df : int
        Their degrees of freedom (informative strata and levels only).
    any_p, main_p : float
        Stratified permutation p-values, ``(1 + #{T* >= T}) / (1 + R)``.
    interaction_p : float
        Exact conditional p-value given both margins (:func:`margin_tables`).
    any_p_chi2, main_p_chi2, interaction_p_chi2 : float
        The same tests' chi-square p-values (asymptotic; unreliable for sparse tables).
    strata : int
        Informative strata (rows with at least one failure and one success).
    replicates : int
        Permutations / bootstrap draws ``R``.
    """

    any_lr: float
    main_lr: float
    interaction_lr: float
    any_df: int
    main_df: int
    interaction_df: int
    any_p: float
    main_p: float
    interaction_p: float
    any_p_chi2: float
    main_p_chi2: float
    interaction_p_chi2: float
    strata: int
    replicates: int


def conditional_draw(
    n: np.ndarray,
    rates: np.ndarray,
    totals: np.ndarray,
    rng: np.random.Generator,
    *,
    tries: int = 16,
) -> np.ndarray:
    """Failures per (stratum, level) with each stratum's total fixed, from the additive model.

    The conditional parametric bootstrap the interaction test used before the exact
    conditional test (:func:`margin_tables`); kept for comparison (``benchmarks``).

    Independent binomials at ``rates`` conditioned on their row sum equal ``totals`` (drawn by
    rejection, ``tries`` candidates per stratum and round): given the total, their law is
    Fisher's noncentral hypergeometric one and depends on the levels' odds ratios only.

    Parameters
    ----------
    n
        ``S x L`` rollouts.
    rates
        ``S x L`` failure rates of an additive logit model.
    totals
        ``S`` failures per stratum (``0 < totals[s] < n[s].sum()``).
    rng
        Source of the draws.
    """
    out = np.zeros_like(n)
    todo = np.arange(n.shape[0])
    for _ in range(10_000):
        draws = rng.binomial(
            n[todo][:, None, :], rates[todo][:, None, :], size=(len(todo), tries, n.shape[1])
        )
        hit = draws.sum(axis=2) == totals[todo][:, None]
        found = hit.any(axis=1)
        first = hit.argmax(axis=1)
        out[todo[found]] = draws[found, first[found]]
        todo = todo[~found]
        if not len(todo):
            return out
    raise RuntimeError("conditional draw did not converge")  # pragma: no cover - p > 1e-6


def _heat_bath_step(
    tables: np.ndarray, n: np.ndarray, log_choose: np.ndarray, rng: np.random.Generator
) -> None:
    """One basic move per chain, in place: rows ``a != b`` and columns ``c != d`` at random, the
    2 x 2 sub-table redrawn from its law given its own margins (weights ``prod C(n, f)``)."""
    chains, strata, levels = tables.shape
    idx = np.arange(chains)
    a = rng.integers(0, strata, chains)
    b = (a + rng.integers(1, strata, chains)) % strata
    c = rng.integers(0, levels, chains)
    d = (c + rng.integers(1, levels, chains)) % levels
    row_a = tables[idx, a, c] + tables[idx, a, d]
    row_b = tables[idx, b, c] + tables[idx, b, d]
    col_c = tables[idx, a, c] + tables[idx, b, c]
    t = np.arange(log_choose.shape[1])[None, :]
    cells = [
        (a, c, t),
        (a, d, row_a[:, None] - t),
        (b, c, col_c[:, None] - t),
        (b, d, row_b[:, None] - col_c[:, None] + t),
    ]
    log_w = np.zeros((chains, t.shape[1]))
    for rows, cols, value in cells:
        size = n[rows, cols][:, None]
        ok = (value >= 0) & (value <= size)
        log_w += np.where(ok, log_choose[size, np.clip(value, 0, log_choose.shape[1] - 1)], -np.inf)
    pick = np.argmax(log_w + rng.gumbel(size=log_w.shape), axis=1)
    tables[idx, a, c] = pick
    tables[idx, a, d] = row_a - pick
    tables[idx, b, c] = col_c - pick
    tables[idx, b, d] = row_b - col_c + pick


def margin_tables(
    n: np.ndarray, f: np.ndarray, replicates: int, rng: np.random.Generator, sweeps: int = 5
) -> np.ndarray:
    """``replicates`` tables exchangeable with ``f`` under "given both margins, probability
    proportional to ``prod C(n_sl, f_sl)``" (the additive logit model's conditional law).

    Besag and Clifford's parallel scheme: the chain of :func:`_heat_bath_step` (reversible
    with that law as its stationary one) runs ``m = sweeps S L`` steps from the observed table
    to a hub table, then ``replicates`` independent chains run ``m`` steps from the hub. Under
    the null the observed table and the replicates are exchangeable however well the chain
    mixes, so ``(1 + #{T* >= T}) / (R + 1)`` is an exact p-value; mixing only buys power.

    Parameters
    ----------
    n, f
        ``S x L`` rollouts and failures.
    replicates
        Tables ``R`` returned.
    rng
        Source of the moves.
    sweeps
        Steps per chain, in units of ``S L``.

    Returns
    -------
    numpy.ndarray
        ``(R, S, L)`` tables with the row and column sums of ``f``.
    """
    from scipy.special import gammaln

    n_, f_ = np.asarray(n, dtype=np.int64), np.asarray(f, dtype=np.int64)
    strata, levels = n_.shape
    if strata < 2 or levels < 2 or replicates <= 0:
        return np.repeat(f_[None], max(replicates, 0), axis=0)
    top = int(n_.max())
    k = np.arange(top + 1)
    log_choose = gammaln(k[:, None] + 1.0) - gammaln(k[None, :] + 1.0)
    log_choose -= gammaln(np.maximum(k[:, None] - k[None, :], 0) + 1.0)
    log_choose = np.where(k[None, :] <= k[:, None], log_choose, -np.inf)
    steps = max(1, sweeps * strata * levels)
    hub = f_[None].copy()
    for _ in range(steps):
        _heat_bath_step(hub, n_, log_choose, rng)
    chains = np.repeat(hub, replicates, axis=0)
    for _ in range(steps):
        _heat_bath_step(chains, n_, log_choose, rng)
    return chains


def _chi2(lr: float, df: int) -> float:
    return 1.0 if df <= 0 else float(stats.chi2.sf(lr, df))


def factor_test(
    n: npt.ArrayLike, f: npt.ArrayLike, *, replicates: int = 999, rng: np.random.Generator
) -> FactorTest:
    """Test one factor on an ``S x L`` table of rollouts ``n`` and failures ``f``.

    Parameters
    ----------
    n, f
        Rows: strata (cells, crossed with the other factors' levels); columns: the levels.
    replicates
        Permutations (``any``, ``main``) and bootstrap draws (``interaction``); 0: chi-square
        p-values only (the Monte Carlo ones are then 1).
    rng
        Source of the permutations and bootstrap draws.

    Returns
    -------
    FactorTest
    """
    n_all = np.asarray(n, dtype=np.int64)
    f_all = np.asarray(f, dtype=np.int64)
    if n_all.ndim != 2 or n_all.shape != f_all.shape:
        raise ValueError(
            f"n and f must be S x L tables of one shape, got {n_all.shape}, {f_all.shape}"
        )
    if np.any(f_all < 0) or np.any(f_all > n_all):
        raise ValueError("failures must lie in 0..n for every stratum and level")
    n_, f_ = _informative(n_all, f_all)
    # levels never observed in an informative stratum carry nothing either
    seen = n_.sum(axis=0) > 0
    n_, f_ = n_[:, seen], f_[:, seen]
    strata, levels = n_.shape
    if strata == 0 or levels < 2:
        return FactorTest(0.0, 0.0, 0.0, 0, 0, 0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, strata, replicates)
    cells_seen = int((n_ > 0).sum())
    any_df = cells_seen - strata
    main_df = levels - 1
    inter_df = max(0, any_df - main_df)

    d_strata = strata_deviance(n_, f_)
    d_add, _ = additive_deviance(n_, f_)
    any_lr, main_lr, inter_lr = d_strata, max(0.0, d_strata - d_add), d_add

    any_hits = main_hits = inter_hits = 0
    if replicates > 0:
        totals = f_.sum(axis=1)
        for table in margin_tables(n_, f_, replicates, rng):
            inter_hits += additive_deviance(n_, table)[0] >= inter_lr - 1e-9
        for _ in range(replicates):
            perm = np.stack(
                [rng.multivariate_hypergeometric(n_[s], int(totals[s])) for s in range(strata)]
            )
            d_s = strata_deviance(n_, perm)
            d_a, _ = additive_deviance(n_, perm)
            any_hits += d_s >= any_lr - 1e-9
            main_hits += d_s - d_a >= main_lr - 1e-9
    denominator = replicates + 1
    return FactorTest(
        any_lr=any_lr,
        main_lr=main_lr,
        interaction_lr=inter_lr,
        any_df=any_df,
        main_df=main_df,
        interaction_df=inter_df,
        any_p=(1 + any_hits) / denominator if replicates else 1.0,
        main_p=(1 + main_hits) / denominator if replicates else 1.0,
        interaction_p=(1 + inter_hits) / denominator if replicates else 1.0,
        any_p_chi2=_chi2(any_lr, any_df),
        main_p_chi2=_chi2(main_lr, main_df),
        interaction_p_chi2=_chi2(inter_lr, inter_df),
        strata=strata,
        replicates=replicates,
    )
