"""Blind spots of any shape: the proximity-constrained fast subset scan (``--pbs-select subset``).

The window scan scores rectangles up to ``W x W``; an L-shaped, diagonal or ring-like blind
spot fits none of them. This scan scores *every subset* of cells within each neighbourhood,
the disk of radius ``r`` (in cells, centre to centre) around each cell for each ``r`` of
``radii``, with the one-sided Bernoulli LLR of the window scan (Kulldorff's score, a function
of the subset's failures ``C`` and rollouts ``N`` only).

Exact by linear-time subset scanning (Neill 2012): for this score the best subset of a set of
cells is one of its ``k`` *prefixes* by priority ``c_i / n_i`` (the ``k`` cells of highest
failure rate, ``k = 1 .. size``), so ``size`` evaluations after one sort find the best of the
``2^size`` subsets of a neighbourhood (checked by brute force in the tests). The best subset
need not be connected: its 4-connected components are reported as regions. Imposing
connectivity exactly is a branch-and-bound over the graph (GraphScan), not done here.

Inference is the window scan's: the statistic is the largest LLR over every neighbourhood's
best subset; the failure labels are permuted over the rollouts (per-cell counts drawn
multivariate-hypergeometrically), ``R`` times, and ``p = (1 + #{T* >= T}) / (R + 1)``, ties
within a relative ``1e-9`` counted as ``>=``. The subset is selected when ``p <= alpha``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.stats.llr import scan_llr
from pytest_pbs.core.stats.selection import permuted_cell_failures

#: Neighbourhood radii, in cells (centre to centre): from one cell's 4 neighbours to a wide disk.
DEFAULT_RADII = (1.0, 1.5, 2.3, 3.2)
#: Permuted maps per block (bounded memory).
_BLOCK = 256
_TIE = 1e-9


def neighbourhoods(n: int, radii: tuple[float, ...] = DEFAULT_RADII) -> list[npt.NDArray[np.int64]]:
    """Flat cell indices of every distinct disk of radius ``r`` around a cell of an ``n x n``
    grid, grouped as ``(count, size)`` arrays of equal-size neighbourhoods."""
    rows, cols = np.divmod(np.arange(n * n), n)
    seen: set[tuple[int, ...]] = set()
    by_size: dict[int, list[tuple[int, ...]]] = {}
    for radius in radii:
        for centre in range(n * n):
            dist = np.hypot(rows - rows[centre], cols - cols[centre])
            members = tuple(int(i) for i in np.flatnonzero(dist <= radius + 1e-9))
            if members not in seen:
                seen.add(members)
                by_size.setdefault(len(members), []).append(members)
    return [np.array(group, dtype=np.int64) for _, group in sorted(by_size.items())]


def best_subsets(
    counts: npt.NDArray[np.int64],
    failures: npt.NDArray[np.int64],
    groups: list[npt.NDArray[np.int64]],
) -> tuple[npt.NDArray[np.float64], list[npt.NDArray[np.int64]]]:
    """Largest subset LLR of each map and, for each, the cells of the subset reaching it.

    Parameters
    ----------
    counts
        ``(n_cells,)`` rollouts per cell.
    failures
        ``(M, n_cells)`` failures per cell of ``M`` maps.
    groups
        Neighbourhoods from :func:`neighbourhoods`.
    """
    m = failures.shape[0]
    n_total = float(counts.sum())
    c_total = failures.sum(axis=1).astype(np.float64)
    best: npt.NDArray[np.float64] = np.zeros(m)
    where: list[tuple[int, int, int]] = [(-1, 0, 0)] * m  # (group, neighbourhood, prefix)
    with np.errstate(divide="ignore", invalid="ignore"):
        rates = np.where(counts > 0, failures / np.maximum(counts, 1), -1.0)
    for g, group in enumerate(groups):
        order = np.argsort(-rates[:, group], axis=2, kind="stable")  # (M, G, k)
        cells = group[None, :, :].repeat(m, axis=0)
        cells = np.take_along_axis(cells, order, axis=2)
        cum_n = np.cumsum(counts[cells], axis=2).astype(np.float64)
        cum_c = np.cumsum(failures[np.arange(m)[:, None, None], cells], axis=2)
        cum_c = cum_c.astype(np.float64)
        llr = scan_llr(cum_c, cum_n, c_total[:, None, None], n_total)
        flat = llr.reshape(m, -1)
        top = flat.argmax(axis=1)
        value = flat[np.arange(m), top]
        better = value > best + _TIE * np.maximum(1.0, best)
        for i in np.flatnonzero(better):
            hood, prefix = divmod(int(top[i]), group.shape[1])
            where[i] = (g, hood, prefix)
        best = np.asarray(np.where(better, value, best), dtype=np.float64)
    subsets: list[npt.NDArray[np.int64]] = []
    for i, (g, hood, prefix) in enumerate(where):
        if g < 0:
            subsets.append(np.zeros(0, dtype=np.int64))
            continue
        order = np.argsort(-rates[i, groups[g][hood]], kind="stable")
        subsets.append(groups[g][hood][order][: prefix + 1])
    return best, subsets


@dataclass(frozen=True)
class SubsetScan:
    """The subset scan of one run.

    Attributes
    ----------
    llr : float
        The best subset's LLR.
    p_value : float
        Permutation p-value of ``llr`` against the permuted maps' best subsets.
    permutations : int
        ``R``.
    cells : numpy.ndarray
        ``N x N`` boolean grid: the best subset (selected or not).
    selected : numpy.ndarray
        ``cells`` when ``p_value <= alpha`` and the subset holds failures, else all ``False``.
    """

    llr: float
    p_value: float
    permutations: int
    cells: npt.NDArray[np.bool_]
    selected: npt.NDArray[np.bool_]


def subset_scan(
    counts: npt.ArrayLike,
    failures: npt.ArrayLike,
    *,
    permutations: int,
    alpha: float,
    rng: np.random.Generator,
    radii: tuple[float, ...] = DEFAULT_RADII,
) -> SubsetScan:
    """Run the proximity-constrained subset scan on ``N x N`` counts (see the module doc)."""
    n_grid = np.asarray(counts, dtype=np.int64)
    c_grid = np.asarray(failures, dtype=np.int64)
    n = n_grid.shape[0]
    groups = neighbourhoods(n, radii)
    flat_n = n_grid.ravel()
    observed, subsets = best_subsets(flat_n, c_grid.reshape(1, -1), groups)
    flat_cells = np.zeros(n * n, dtype=bool)
    flat_cells[subsets[0]] = True
    cells = flat_cells.reshape(n, n)
    larger = 0
    total = int(c_grid.sum())
    for start in range(0, permutations, _BLOCK):
        size = min(_BLOCK, permutations - start)
        drawn = permuted_cell_failures(flat_n, total, size, rng)
        maxima, _ = best_subsets(flat_n, drawn, groups)
        larger += int((maxima >= observed[0] - _TIE * max(1.0, observed[0])).sum())
    p_value = (1.0 + larger) / (permutations + 1.0) if permutations > 0 else 1.0
    significant = permutations > 0 and p_value <= alpha and observed[0] > 0
    return SubsetScan(
        llr=float(observed[0]),
        p_value=p_value,
        permutations=permutations,
        cells=cells,
        selected=cells & significant & (n_grid > 0),
    )
