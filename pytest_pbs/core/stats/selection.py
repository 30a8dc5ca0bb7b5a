"""Cell selection rules: ``top:M``, ``kneedle`` and ``significant`` (docs/method.md §3)."""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass
from typing import TypeVar, overload

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.stats.llr import scan_llr
from pytest_pbs.errors import PbsInputError

#: A summed-area table of counts or of float scores.
_Table = TypeVar("_Table", npt.NDArray[np.int64], npt.NDArray[np.float64])

BoolGrid = npt.NDArray[np.bool_]

#: Relative tolerance when comparing a permutation maximum with an observed LLR: equal
#: statistics computed in a different order must count as ties (">=").
_TIE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class SelectionRule:
    """A parsed ``--select`` value.

    Attributes
    ----------
    kind : str
        ``"top"``, ``"kneedle"``, ``"significant"``, ``"mixture"`` (cells whose posterior of
        the blind-spot class of a two-class binomial mixture exceeds 1/2, inside the windows
        the scan accepted, when the scan is significant and the fit usable; see
        :mod:`pytest_pbs.core.search.mixture`), ``"subset"`` (the best subset of cells of any
        shape, :mod:`pytest_pbs.core.stats.subsets`) or ``"margin"`` (the estimated region
        ``{p >= mean(p) + delta}``, :mod:`pytest_pbs.core.stats.margin`).
    m : int or None
        Number of cells for ``top``; ``None`` otherwise.
    delta : float or None
        The risk margin of ``margin``; ``None`` otherwise.
    """

    kind: str
    m: int | None = None
    delta: float | None = None

    @classmethod
    def parse(cls, text: object, where: str = "--select") -> SelectionRule:
        """Parse ``top:M``, ``kneedle``, ``significant``, ``mixture``, ``subset`` or
        ``margin:D``; ``where`` is named in errors."""
        if isinstance(text, SelectionRule):
            return text
        value = str(text).strip().lower()
        if value in ("kneedle", "significant", "mixture", "subset"):
            return cls(value)
        match = re.fullmatch(r"top:(\d+)", value)
        if match and int(match.group(1)) >= 1:
            return cls("top", int(match.group(1)))
        match = re.fullmatch(r"margin:(\d*\.?\d+)", value)
        if match and 0 < float(match.group(1)) < 1:
            return cls("margin", delta=float(match.group(1)))
        raise PbsInputError(
            f"invalid selection {text!r} from {where}: expected top:M (M >= 1), kneedle, "
            "significant, mixture, subset or margin:D (0 < D < 1)"
        )

    def __str__(self) -> str:
        if self.kind == "top":
            return f"top:{self.m}"
        if self.kind == "margin":
            return f"margin:{self.delta:g}"
        return self.kind


def select_top_m(llr: npt.ArrayLike, m: int) -> BoolGrid:
    """The ``m`` cells of highest LLR (ties by row-major index); cells with LLR 0 never."""
    scores = np.asarray(llr, dtype=np.float64)
    flat = scores.ravel()
    order = np.argsort(-flat, kind="stable")[:m]
    chosen = np.zeros(flat.shape, dtype=bool)
    chosen[order] = flat[order] > 0
    return chosen.reshape(scores.shape)


@dataclass(frozen=True)
class KneedleResult:
    """Outcome of the Kneedle selection.

    Attributes
    ----------
    selected : numpy.ndarray
        Boolean grid of selected cells.
    knee : int or None
        1-based rank of the knee among the positive LLRs; ``None`` when no knee was found.
    note : str or None
        Why nothing was selected, when that happened.
    """

    selected: BoolGrid
    knee: int | None
    note: str | None


def select_kneedle(llr: npt.ArrayLike) -> KneedleResult:
    """Select ranks ``1..knee`` of the positive LLRs sorted descending, the knee from kneed.

    Uses ``kneed.KneeLocator(x, y, curve="convex", direction="decreasing", S=1.0)`` with
    ``x = 1..m``. When no knee is found, nothing is selected and ``note`` says so.
    """
    from kneed import KneeLocator

    scores = np.asarray(llr, dtype=np.float64)
    flat = scores.ravel()
    positive = np.flatnonzero(flat > 0)
    order = positive[np.argsort(-flat[positive], kind="stable")]
    empty = np.zeros(scores.shape, dtype=bool)
    if order.size < 3:
        return KneedleResult(empty, None, f"no knee: only {order.size} cells have LLR > 0")
    x = np.arange(1, order.size + 1)
    y = flat[order]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        knee = KneeLocator(x, y, curve="convex", direction="decreasing", S=1.0).knee
    if knee is None:
        return KneedleResult(empty, None, "no knee found in the sorted cell LLRs")
    knee_rank = int(knee)
    chosen = np.zeros(flat.shape, dtype=bool)
    chosen[order[:knee_rank]] = True
    return KneedleResult(chosen.reshape(scores.shape), knee_rank, None)


@dataclass(frozen=True)
class Window:
    """An axis-aligned rectangle of cells scored by the window scan.

    Attributes
    ----------
    row, col : int
        Lower-left cell (smallest row and column).
    height, width : int
        Size in cells (rows, columns).
    llr : float
        LLR of the window.
    p_value : float
        Permutation p-value of the window against the distribution of the maximum window LLR.
    """

    row: int
    col: int
    height: int
    width: int
    llr: float
    p_value: float

    def cells(self) -> list[tuple[int, int]]:
        """The window's cells in row-major order."""
        return window_cells(self.row, self.col, self.height, self.width)


@dataclass(frozen=True)
class ScanResult:
    """Result of the Kulldorff-style window scan with permutation inference.

    Attributes
    ----------
    p_value : float
        Scan p-value ``(1 + #{max_perm >= max_obs}) / (R + 1)``, in ``(0, 1]``.
    max_llr : float
        Largest observed window LLR.
    critical_llr : float
        The acceptance threshold of the first scan: ``sorted_max[R - floor(alpha (R + 1))]``
        of the ascending permutation maxima. A window is accepted when its LLR exceeds it,
        which is the same as its Monte Carlo p-value being ``<= alpha``; ``inf`` when no
        permutations ran or ``1 / (R + 1) > alpha``.
    alpha : float
        Family-wise error level of each scan step.
    permutations : int
        Number of label permutations ``R`` per scan step.
    max_window : int
        Largest window side ``W`` in cells.
    accepted : tuple of Window
        Accepted windows in the order found: the primary window, then each secondary window
        found by rescanning with the earlier windows' cells removed (its ``p_value`` is
        against that rescan's own permutation maxima).
    selected : numpy.ndarray
        Boolean grid: cells of the accepted windows that hold rollouts.
    """

    p_value: float
    max_llr: float
    critical_llr: float
    alpha: float
    permutations: int
    max_window: int
    accepted: tuple[Window, ...]
    selected: BoolGrid


def check_permutations(permutations: int, alpha: float) -> str | None:
    """Why ``R`` permutations cannot give a significant scan at ``alpha``; ``None`` if they can.

    The smallest Monte Carlo p-value is ``1 / (R + 1)``, so with ``1 / (R + 1) > alpha`` no
    blind spot can ever be significant. ``R = 0`` (no scan) is allowed.
    """
    if permutations <= 0 or 1.0 / (permutations + 1) <= alpha * (1 + 1e-12):
        return None
    least = math.ceil(1.0 / alpha - 1 - 1e-9)
    return (
        f"permutations R = {permutations} with alpha = {alpha:g}: the smallest scan p-value "
        f"1/(R+1) = {1.0 / (permutations + 1):.4g} is above alpha, so no blind spot could ever "
        f"be significant; use R >= {least} (default 999) or R = 0 to skip the scan"
    )


def critical_index(permutations: int, alpha: float) -> int | None:
    """Index ``R - floor(alpha (R + 1))`` of the critical value in the ascending maxima."""
    exceed = math.floor(alpha * (permutations + 1) + 1e-9)
    if permutations <= 0 or exceed < 1:
        return None
    return permutations - exceed


def window_shapes(n: int, max_window: int) -> list[tuple[int, int]]:
    """Window sizes ``(h, w)``, ``1 <= h, w <= min(W, n)``, in the scan's order (h, then w)."""
    side = min(max_window, n)
    return [(h, w) for h in range(1, side + 1) for w in range(1, side + 1)]


@overload
def summed_area(grid: npt.ArrayLike) -> npt.NDArray[np.int64]: ...
@overload
def summed_area(grid: npt.ArrayLike, dtype: type[np.int64]) -> npt.NDArray[np.int64]: ...
@overload
def summed_area(grid: npt.ArrayLike, dtype: type[np.float64]) -> npt.NDArray[np.float64]: ...
def summed_area(grid: npt.ArrayLike, dtype: type[np.generic] = np.int64) -> np.ndarray:
    """Summed-area table ``S`` of ``(..., n, n)`` values (integers unless ``dtype`` says
    otherwise), ``S[..., i, j] = sum grid[..., :i, :j]``."""
    values = np.asarray(grid, dtype=dtype)
    shape = (*values.shape[:-2], values.shape[-2] + 1, values.shape[-1] + 1)
    table = np.zeros(shape, dtype=dtype)
    table[..., 1:, 1:] = values.cumsum(axis=-1).cumsum(axis=-2)
    return table


def block_sums(table: _Table, h: int, w: int) -> _Table:
    """Sums of every ``h x w`` window from a summed-area table: ``(..., n-h+1, n-w+1)``,
    indexed by the window's lower-left cell ``[row, col]``."""
    rows = table.shape[-2] - h
    cols = table.shape[-1] - w
    return (
        table[..., h:, w:]
        - table[..., :rows, w:]
        - table[..., h:, :cols]
        + table[..., :rows, :cols]
    )


def window_cells(row: int, col: int, height: int, width: int) -> list[tuple[int, int]]:
    """The cells of the ``height x width`` window at ``(row, col)``, row-major."""
    return [(r, c) for r in range(row, row + height) for c in range(col, col + width)]


def window_llrs(
    counts: npt.ArrayLike,
    failures: npt.ArrayLike,
    max_window: int,
    removed: BoolGrid | None = None,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """LLR of every window from per-cell counts (summed-area tables, no window matrix).

    Parameters
    ----------
    counts, failures
        ``N x N`` rollouts and failures per cell.
    max_window
        Largest window side ``W``.
    removed
        Cells left out of the data (their rollouts are not counted in the totals, and no
        window holding one is scored: its LLR is 0).

    Returns
    -------
    shapes : numpy.ndarray
        ``(n_windows, 4)`` integer array of ``(row, col, height, width)`` in the scan's order
        (h, w, then row-major lower-left cell).
    llr : numpy.ndarray
        ``(n_windows,)`` window LLRs.
    """
    n_grid = np.asarray(counts, dtype=np.int64)
    c_grid = np.asarray(failures, dtype=np.int64)
    n = n_grid.shape[0]
    gone = np.zeros((n, n), dtype=bool) if removed is None else np.asarray(removed, dtype=bool)
    n_grid = np.where(gone, 0, n_grid)
    c_grid = np.where(gone, 0, c_grid)
    n_total, c_total = float(n_grid.sum()), float(c_grid.sum())
    tn, tc, tg = summed_area(n_grid), summed_area(c_grid), summed_area(gone.astype(np.int64))
    shapes: list[npt.NDArray[np.int64]] = []
    values: list[npt.NDArray[np.float64]] = []
    for h, w in window_shapes(n, max_window):
        rows, cols = np.meshgrid(np.arange(n - h + 1), np.arange(n - w + 1), indexing="ij")
        shapes.append(
            np.stack(
                [rows.ravel(), cols.ravel(), np.full(rows.size, h), np.full(rows.size, w)], axis=1
            )
        )
        llr = scan_llr(block_sums(tc, h, w), block_sums(tn, h, w), c_total, n_total)
        values.append(np.where(block_sums(tg, h, w) > 0, 0.0, llr).ravel())
    return np.concatenate(shapes).astype(np.int64), np.concatenate(values)


def permuted_cell_failures(
    counts: npt.ArrayLike, n_failures: int, permutations: int, rng: np.random.Generator
) -> npt.NDArray[np.int64]:
    """Per-cell failure counts under ``permutations`` random relabellings of the rollouts.

    Permuting the failure labels over the rollouts (positions fixed) puts the ``n_failures``
    labels on a uniformly random subset of the rollouts, so the per-cell failure counts are
    multivariate hypergeometric with the cells' rollout counts as colours; they are drawn as
    such (``Generator.multivariate_hypergeometric``, ``method="marginals"``), without any
    ``R x n`` array of labels.

    Returns
    -------
    numpy.ndarray
        ``(permutations, n_cells)`` failure counts (cells flattened row-major).
    """
    colours = np.asarray(counts, dtype=np.int64).ravel()
    if permutations <= 0:
        return np.zeros((0, colours.size), dtype=np.int64)
    if n_failures <= 0:
        return np.zeros((permutations, colours.size), dtype=np.int64)
    if n_failures >= int(colours.sum()):
        return np.tile(colours, (permutations, 1))
    return np.asarray(
        rng.multivariate_hypergeometric(colours, n_failures, size=permutations, method="marginals"),
        dtype=np.int64,
    )


#: Upper bound on the integers held per chunk of permutations (about 64 MB of int64).
_CHUNK_ELEMENTS = 8_000_000


def permutation_maxima(
    counts: npt.ArrayLike,
    failures: npt.ArrayLike,
    max_window: int,
    permutations: int,
    rng: np.random.Generator,
    removed: BoolGrid | None = None,
) -> npt.NDArray[np.float64]:
    """Ascending maxima of the window LLR over ``permutations`` label permutations.

    Only the rollouts of cells not ``removed`` are permuted, and only windows free of removed
    cells are scored (the same windows :func:`window_llrs` scores). Works in chunks of
    permutations, so memory stays bounded whatever ``R`` and ``N``.
    """
    n_grid = np.asarray(counts, dtype=np.int64)
    n = n_grid.shape[0]
    gone = np.zeros((n, n), dtype=bool) if removed is None else np.asarray(removed, dtype=bool)
    n_grid = np.where(gone, 0, n_grid)
    c_total = int(np.where(gone, 0, np.asarray(failures, dtype=np.int64)).sum())
    n_total = float(n_grid.sum())
    tn, tg = summed_area(n_grid), summed_area(gone.astype(np.int64))
    shapes = window_shapes(n, max_window)
    window_n = [block_sums(tn, h, w).astype(np.float64) for h, w in shapes]
    blocked = [block_sums(tg, h, w) > 0 for h, w in shapes]
    lookups = [
        _llr_lookup(n_in, block, c_total, n_total, permutations)
        for n_in, block in zip(window_n, blocked, strict=True)
    ]
    maxima = np.zeros(max(permutations, 0))
    chunk = max(1, _CHUNK_ELEMENTS // ((n + 1) * (n + 1) * 4))
    for start in range(0, max(permutations, 0), chunk):
        size = min(chunk, permutations - start)
        perm = permuted_cell_failures(n_grid, c_total, size, rng).reshape(size, n, n)
        table = summed_area(perm)
        best = np.zeros(size)
        for (h, w), n_in, block, lookup in zip(shapes, window_n, blocked, lookups, strict=True):
            c_in = block_sums(table, h, w)
            if lookup is not None:
                values, index = lookup
                llr = values[index[None], c_in]
            else:
                llr = scan_llr(c_in, n_in[None], float(c_total), n_total)
                llr = np.where(block[None], 0.0, llr)
            best = np.maximum(best, llr.reshape(size, -1).max(axis=1))
        maxima[start : start + size] = best
    return np.sort(maxima)


#: Largest lookup table of window LLRs by (window size, failures inside) kept in memory.
_LOOKUP_ELEMENTS = 4_000_000


def _llr_lookup(
    n_in: npt.NDArray[np.float64],
    blocked: BoolGrid,
    c_total: int,
    n_total: float,
    permutations: int,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]] | None:
    """``(table, index)`` with ``table[index[r, c], k]`` the LLR of window ``(r, c)`` holding
    ``k`` failures (0 for blocked windows): the same :func:`scan_llr` values, computed once per
    distinct window size instead of once per permutation. ``None`` when the table would be
    larger than the direct computation (or than ``_LOOKUP_ELEMENTS``)."""
    sizes = np.where(blocked, -1.0, n_in)
    unique, index = np.unique(sizes, return_inverse=True)
    width = c_total + 1
    cells = unique.size * width
    if cells > _LOOKUP_ELEMENTS or cells > permutations * n_in.size:
        return None
    k = np.arange(width, dtype=np.float64)[None, :]
    table = scan_llr(k, np.maximum(unique, 0.0)[:, None], float(c_total), n_total)
    table = np.where((unique < 0)[:, None] | (k > np.maximum(unique, 0.0)[:, None]), 0.0, table)
    return table, index.reshape(n_in.shape).astype(np.int64)


def monte_carlo_p(maxima: npt.NDArray[np.float64], value: float) -> float:
    """``(1 + #{maxima >= value}) / (R + 1)`` with a relative tie tolerance; 1 when ``R = 0``."""
    if maxima.size == 0:
        return 1.0
    threshold = value - _TIE_TOLERANCE * max(1.0, abs(value))
    exceed = maxima.size - np.searchsorted(maxima, threshold, side="left")
    return float((1 + exceed) / (maxima.size + 1))


def scan_counts(
    counts: npt.ArrayLike,
    failures: npt.ArrayLike,
    *,
    max_window: int = 3,
    permutations: int = 999,
    alpha: float = 0.05,
    rng: np.random.Generator,
    removed: BoolGrid | None = None,
    max_steps: int | None = None,
) -> ScanResult:
    """Window scan on per-cell counts, secondary blind spots by iterative rescanning.

    Step 1 scores every window (:func:`window_llrs`), draws the permutation maxima
    (:func:`permutation_maxima`) and accepts the best window if its Monte Carlo p-value is
    ``<= alpha``. Each later step removes the cells of the windows accepted so far (their
    rollouts leave the data: the rescan tests the rest of the table against its own null),
    rescans with fresh permutations and accepts its best window at ``alpha`` again; the scan
    stops at the first step whose best window is not significant.

    Parameters
    ----------
    counts, failures
        ``N x N`` rollouts and failures per cell.
    max_window
        Largest window side ``W``.
    permutations
        Label permutations ``R`` per step (0: no inference, nothing accepted, p-value 1).
    alpha
        Level of each step.
    rng
        Source of the permutations (consumed step by step, so the result is deterministic).
    removed
        Cells left out from the start (e.g. a baseline's known blind spots).
    max_steps
        Stop after this many accepted windows (``None``: until a step is not significant).
    """
    n_grid = np.asarray(counts, dtype=np.int64)
    c_grid = np.asarray(failures, dtype=np.int64)
    n = n_grid.shape[0]
    gone = np.zeros((n, n), dtype=bool) if removed is None else np.asarray(removed, dtype=bool)
    gone = gone.copy()
    accepted: list[Window] = []
    scan_p, max_obs, critical = 1.0, 0.0, float("inf")
    step = 0
    while True:
        shapes, observed = window_llrs(n_grid, c_grid, max_window, gone)
        best = int(np.argmax(observed)) if observed.size else 0
        value = float(observed[best]) if observed.size else 0.0
        # Step 0 always draws its maxima (the critical LLR is reported, and power needs it).
        if permutations > 0 and (value > 0 or step == 0):
            maxima = permutation_maxima(n_grid, c_grid, max_window, permutations, rng, gone)
        else:
            maxima = np.zeros(0)
        p_value = monte_carlo_p(maxima, value) if value > 0 else 1.0
        if step == 0:
            scan_p, max_obs = p_value, value
            index = critical_index(permutations, alpha) if maxima.size else None
            critical = float(maxima[index]) if index is not None else float("inf")
        if value <= 0 or maxima.size == 0 or p_value > alpha:
            break
        r, c, h, w = (int(v) for v in shapes[best])
        accepted.append(Window(row=r, col=c, height=h, width=w, llr=value, p_value=p_value))
        gone[r : r + h, c : c + w] = True
        step += 1
        if max_steps is not None and step >= max_steps:
            break
    selected = np.zeros((n, n), dtype=bool)
    for window in accepted:
        selected[
            window.row : window.row + window.height, window.col : window.col + window.width
        ] = True
    return ScanResult(
        p_value=scan_p,
        max_llr=max_obs,
        critical_llr=critical,
        alpha=alpha,
        permutations=permutations,
        max_window=max_window,
        accepted=tuple(accepted),
        selected=selected & (n_grid > 0),
    )


def window_scan(
    cell_index: npt.ArrayLike,
    failed: npt.ArrayLike,
    n: int,
    *,
    max_window: int = 3,
    permutations: int = 999,
    alpha: float = 0.05,
    rng: np.random.Generator,
) -> ScanResult:
    """:func:`scan_counts` on per-rollout cells and labels.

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
        Number of label permutations ``R`` per step (0 skips inference: p-value 1, nothing
        accepted).
    alpha
        Level of each scan step.
    rng
        Source of the permutations.
    """
    cells = np.asarray(cell_index, dtype=np.int64)
    labels = np.asarray(failed, dtype=bool)
    counts = np.bincount(cells, minlength=n * n).reshape(n, n)
    failures = np.bincount(cells[labels], minlength=n * n).reshape(n, n)
    return scan_counts(
        counts,
        failures,
        max_window=max_window,
        permutations=permutations,
        alpha=alpha,
        rng=rng,
    )
