"""Test reference: the window scan as it was before summed-area tables and per-cell permutations.

Kept verbatim (N^4 window-membership matrix, an ``R x n`` array of permuted rollout labels,
Kulldorff's secondary-cluster rule against the primary maxima) so that the product scan is
pinned against it: identical window LLRs and primary window, equal in distribution p-values.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.stats.llr import scan_llr
from pytest_pbs.core.stats.selection import ScanResult, Window

_TIE_TOLERANCE = 1e-9


def window_membership(
    n: int, max_window: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """All ``h x w`` windows with ``1 <= h, w <= max_window`` on an ``n x n`` grid.

    Returns
    -------
    shapes : numpy.ndarray
        ``(n_windows, 4)`` integer array of ``(row, col, height, width)``.
    membership : numpy.ndarray
        ``(n_windows, n * n)`` 0/1 matrix: window j holds flat cell i.
    """
    side = min(max_window, n)
    shapes = [
        (r, c, h, w)
        for h in range(1, side + 1)
        for w in range(1, side + 1)
        for r in range(n - h + 1)
        for c in range(n - w + 1)
    ]
    membership = np.zeros((len(shapes), n * n), dtype=np.float64)
    for j, (r, c, h, w) in enumerate(shapes):
        block = np.zeros((n, n), dtype=np.float64)
        block[r : r + h, c : c + w] = 1.0
        membership[j] = block.ravel()
    return np.asarray(shapes, dtype=np.int64), membership


def permuted_cell_failures(
    cell_index: npt.ArrayLike,
    n_failures: int,
    n_cells: int,
    permutations: int,
    rng: np.random.Generator,
) -> npt.NDArray[np.float64]:
    """Per-cell failure counts under ``permutations`` random relabellings of the rollouts.

    Each permutation places the ``n_failures`` failure labels on a uniformly random subset of
    the rollouts (positions fixed), which is a permutation of the labels.

    Returns
    -------
    numpy.ndarray
        ``(permutations, n_cells)`` failure counts.
    """
    cells = np.asarray(cell_index, dtype=np.int64)
    n_rollouts = cells.size
    counts = np.zeros((permutations, n_cells), dtype=np.float64)
    if n_failures == 0 or permutations == 0:
        return counts
    if n_failures >= n_rollouts:
        counts[:] = np.bincount(cells, minlength=n_cells)
        return counts
    keys = rng.random((permutations, n_rollouts))
    failed = np.argpartition(keys, n_failures - 1, axis=1)[:, :n_failures]
    flat = (np.arange(permutations)[:, None] * n_cells + cells[failed]).ravel()
    return (
        np.bincount(flat, minlength=permutations * n_cells)
        .reshape(permutations, n_cells)
        .astype(np.float64)
    )


def reference_window_scan(
    cell_index: npt.ArrayLike,
    failed: npt.ArrayLike,
    n: int,
    *,
    max_window: int = 3,
    permutations: int = 999,
    alpha: float = 0.05,
    rng: np.random.Generator,
) -> ScanResult:
    """Kulldorff-style scan over windows up to ``max_window x max_window`` cells.

    Parameters
    ----------
    cell_index
        Flat cell index ``row * n + col`` of every rollout (error outcomes excluded).
    failed
        Failure label of every rollout.
    n
        Grid size.
    max_window
        Largest window side ``W``; 1 is the plain per-cell scan.
    permutations
        Number of label permutations ``R`` (0 skips inference: p-value 1, nothing accepted).
    alpha
        Family-wise error level for accepting windows.
    rng
        Source of the permutations.
    """
    cells = np.asarray(cell_index, dtype=np.int64)
    labels = np.asarray(failed, dtype=bool)
    n_cells = n * n
    counts = np.bincount(cells, minlength=n_cells).astype(np.float64)
    failures = np.bincount(cells, weights=labels.astype(np.float64), minlength=n_cells)
    n_total = float(cells.size)
    c_total = float(labels.sum())

    shapes, membership = window_membership(n, max_window)
    window_n = membership @ counts
    observed = scan_llr(membership @ failures, window_n, c_total, n_total)
    max_obs = float(observed.max()) if observed.size else 0.0

    if permutations > 0:
        perm_failures = permuted_cell_failures(cells, int(c_total), n_cells, permutations, rng)
        perm_llr = scan_llr(perm_failures @ membership.T, window_n[None, :], c_total, n_total)
        maxima = np.sort(perm_llr.max(axis=1))
    else:
        maxima = np.zeros(0)

    def p_of(value: float) -> float:
        if maxima.size == 0:
            return 1.0
        threshold = value - _TIE_TOLERANCE * max(1.0, abs(value))
        exceed = maxima.size - np.searchsorted(maxima, threshold, side="left")
        return float((1 + exceed) / (maxima.size + 1))

    scan_p = p_of(max_obs) if max_obs > 0 else 1.0
    critical = float(np.quantile(maxima, 1 - alpha)) if maxima.size else float("inf")

    accepted: list[Window] = []
    taken = np.zeros(n_cells, dtype=bool)
    for j in np.argsort(-observed, kind="stable"):
        value = float(observed[j])
        if value <= 0:
            break
        p_value = p_of(value)
        if p_value > alpha:
            break  # windows are visited in descending LLR, so no later one can pass
        member = membership[j] > 0
        if (taken & member).any():
            continue
        taken |= member
        r, c, h, w = (int(v) for v in shapes[j])
        accepted.append(Window(row=r, col=c, height=h, width=w, llr=value, p_value=p_value))

    return ScanResult(
        p_value=scan_p,
        max_llr=max_obs,
        critical_llr=critical,
        alpha=alpha,
        permutations=permutations,
        max_window=max_window,
        accepted=tuple(accepted),
        selected=taken.reshape(n, n),
    )
