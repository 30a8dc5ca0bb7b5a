"""The one-sided Bernoulli scan statistic (Kulldorff; SaTScan's Bernoulli model).

For a set of cells ``A`` with ``n_in, c_in`` rollouts and failures inside and ``n_out, c_out``
outside::

    logL(k, n, q) = k log q + (n - k) log(1 - q)           (0 log 0 = 0)
    LLR(A) = [p_in > p_out] * (logL(c_in, n_in, p_in) + logL(c_out, n_out, p_out)
                               - logL(c_in + c_out, n_in + n_out, p))
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
ArrayLike = npt.ArrayLike


def log_likelihood(k: ArrayLike, n: ArrayLike) -> FloatArray:
    """Bernoulli log-likelihood of ``k`` failures in ``n`` trials at the MLE rate ``k / n``.

    Zero where ``n == 0`` (an empty set contributes nothing).
    """
    k_arr = np.asarray(k, dtype=np.float64)
    n_arr = np.asarray(n, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(n_arr > 0, k_arr / np.where(n_arr > 0, n_arr, 1.0), 0.0)
    from scipy.special import xlogy  # scipy on use, not at plugin load

    return np.asarray(xlogy(k_arr, q) + xlogy(n_arr - k_arr, 1.0 - q), dtype=np.float64)


def scan_llr(
    c_in: ArrayLike, n_in: ArrayLike, c_total: ArrayLike, n_total: ArrayLike
) -> FloatArray:
    """One-sided Bernoulli LLR of the sets with ``(c_in, n_in)`` inside, given the totals.

    All arguments broadcast; the result has their broadcast shape. The LLR is 0 where the set
    or its complement is empty, and where the inside rate is not above the outside rate.

    Parameters
    ----------
    c_in, n_in
        Failures and rollouts inside the set.
    c_total, n_total
        Failures and rollouts over the whole workspace.
    """
    c_in_a = np.asarray(c_in, dtype=np.float64)
    n_in_a = np.asarray(n_in, dtype=np.float64)
    c_out = np.asarray(c_total, dtype=np.float64) - c_in_a
    n_out = np.asarray(n_total, dtype=np.float64) - n_in_a
    with np.errstate(divide="ignore", invalid="ignore"):
        higher = (n_in_a > 0) & (n_out > 0) & (c_in_a * n_out > c_out * n_in_a)
    llr = (
        log_likelihood(c_in_a, n_in_a)
        + log_likelihood(c_out, n_out)
        - log_likelihood(c_in_a + c_out, n_in_a + n_out)
    )
    # Rounding can leave a tiny negative value on sets whose rates barely differ.
    return np.where(higher, np.maximum(llr, 0.0), 0.0)


def cell_llr(failures: ArrayLike, counts: ArrayLike) -> FloatArray:
    """Per-cell score ``LLR_i = LLR({g_i})`` for arrays of per-cell failures and rollouts."""
    failures_a = np.asarray(failures, dtype=np.float64)
    counts_a = np.asarray(counts, dtype=np.float64)
    return scan_llr(failures_a, counts_a, failures_a.sum(), counts_a.sum())


def set_llr(mask: ArrayLike, failures: ArrayLike, counts: ArrayLike) -> float:
    """LLR of the set of cells where ``mask`` is true (e.g. the union of selected cells)."""
    mask_a = np.asarray(mask, dtype=bool)
    failures_a = np.asarray(failures, dtype=np.float64)
    counts_a = np.asarray(counts, dtype=np.float64)
    return float(
        scan_llr(failures_a[mask_a].sum(), counts_a[mask_a].sum(), failures_a.sum(), counts_a.sum())
    )
