"""The delta-region itself: cells whose failure rate is ``delta`` above the mean (``margin:D``).

The paper's blind spot for a risk margin ``delta`` is ``{p >= mean(p) + delta}``. This rule
estimates that set directly. Each cell's rate is shrunk towards its neighbourhood,
``p~_i = (c_i + s m_i) / (n_i + s)``, with ``m_i`` the pooled rate of its (up to 8) neighbours
with rollouts and ``s = 4`` pseudo-rollouts (the shrinkage ``refine`` uses; not chosen on the
maps this rule is evaluated on); the mean is estimated by the mean of ``p~`` over the cells
with rollouts (cells are of equal area, so this estimates the area mean of ``p``); a cell is
selected when ``p~_i >= mean + delta``. Gated like ``mixture``: nothing is selected unless the
scan (window or subset) found a blind spot at ``alpha``, so a flat field selects nothing.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

#: Pseudo-rollouts of the neighbourhood shrinkage.
SHRINK = 4.0


def neighbour_sums(grid: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Sum of each cell's 8 neighbours (the grid's edge padded with zeros)."""
    values = np.asarray(grid, dtype=np.float64)
    padded = np.pad(values, 1)
    h, w = values.shape
    total = np.zeros((h, w))
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr or dc:
                total += padded[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
    return total


def shrunk_rates(
    counts: npt.ArrayLike, failures: npt.ArrayLike, shrink: float = SHRINK
) -> npt.NDArray[np.float64]:
    """``p~ = (c + s m) / (n + s)``, ``m`` the neighbours' pooled rate (the overall rate where a
    cell has no neighbour with rollouts); ``nan`` where a cell has no rollouts."""
    n = np.asarray(counts, dtype=np.float64)
    c = np.asarray(failures, dtype=np.float64)
    overall = c.sum() / max(n.sum(), 1.0)
    near_n, near_c = neighbour_sums(n), neighbour_sums(c)
    with np.errstate(divide="ignore", invalid="ignore"):
        local = np.where(near_n > 0, near_c / near_n, overall)
        shrunk = (c + shrink * local) / (n + shrink)
    return np.asarray(np.where(n > 0, shrunk, np.nan), dtype=np.float64)


def margin_selection(
    counts: npt.ArrayLike, failures: npt.ArrayLike, delta: float, *, gate: bool = True
) -> npt.NDArray[np.bool_]:
    """Cells estimated in ``{p >= mean(p) + delta}`` (``gate``: the scan was significant)."""
    rates = shrunk_rates(counts, failures)
    if not gate or not np.isfinite(rates).any():
        return np.zeros(rates.shape, dtype=bool)
    mean = float(np.nanmean(rates))
    return np.asarray(np.nan_to_num(rates, nan=-1.0) >= mean + delta, dtype=bool)
