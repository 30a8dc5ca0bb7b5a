"""Cell selection rules: ``top:M``, ``kneedle`` and ``significant`` (METHOD section 3)."""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.stats.llr import scan_llr
from pytest_pbs.errors import PbsInputError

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
        ``"top"``, ``"kneedle"``, ``"significant"`` or ``"mixture"`` (cells whose posterior of
        the blind-spot class of a two-class binomial mixture exceeds 1/2, when the window scan
        is significant; see :mod:`pytest_pbs.core.search.mixture`).
    m : int or None
        Number of cells for ``top``; ``None`` otherwise.
    """

    kind: str
    m: int | None = None

    @classmethod
    def parse(cls, text: object, where: str = "--select") -> SelectionRule:
        """Parse ``top:M``, ``kneedle`` or ``significant``; ``where`` is named in errors."""
        if isinstance(text, SelectionRule):
            return text
        value = str(text).strip().lower()
        if value in ("kneedle", "significant", "mixture"):
            return cls(value)
        match = re.fullmatch(r"top:(\d+)", value)
        if match and int(match.group(1)) >= 1:
            return cls("top", int(match.group(1)))
        raise PbsInputError(
            f"invalid selection {text!r} from {where}: expected top:M (M >= 1), kneedle, "
            "significant or mixture"
        )

    def __str__(self) -> str:
        return f"top:{self.m}" if self.kind == "top" else self.kind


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
        return [
            (r, c)
            for r in range(self.row, self.row + self.height)
            for c in range(self.col, self.col + self.width)
        ]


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
        The ``(1 - alpha)`` quantile of the permutation maxima (informational; acceptance uses
        each window's own p-value, which is equivalent up to ties).
    alpha : float
        Family-wise error level.
    permutations : int
        Number of label permutations ``R``.
    max_window : int
        Largest window side ``W`` in cells.
    accepted : tuple of Window
        Windows accepted by Kulldorff's secondary-cluster rule, in descending LLR.
    selected : numpy.ndarray
        Boolean grid: cells of the accepted windows.
    """

    p_value: float
    max_llr: float
    critical_llr: float
    alpha: float
    permutations: int
    max_window: int
    accepted: tuple[Window, ...]
    selected: BoolGrid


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
