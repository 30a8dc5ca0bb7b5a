"""What the gate says changed: cells where failure rose (new, grown, moved), known blind spots.

Pure bookkeeping over the tests' results: which accepted windows touch which known blind spot,
the words of each reason, the world bounds of a set of cells.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from pytest_pbs.core.gate.runs import Cell, RunSummary
from pytest_pbs.core.stats.regions import connected_regions
from pytest_pbs.core.stats.rise_scan import RiseWindow

Bounds = tuple[float, float, float, float]


def cells_text(cells: Iterable[Cell]) -> str:
    """``r1c2 r1c3`` in row-major order."""
    return " ".join(f"r{r}c{c}" for r, c in sorted(cells))


def bounds_of(run: RunSummary, cells: Sequence[Cell]) -> Bounds:
    """World bounds ``(xmin, xmax, ymin, ymax)`` of the cells' bounding box."""
    x0, x1, y0, y1 = run.workspace
    dx, dy = (x1 - x0) / run.grid, (y1 - y0) / run.grid
    return (
        x0 + min(c for _, c in cells) * dx,
        x0 + (max(c for _, c in cells) + 1) * dx,
        y0 + min(r for r, _ in cells) * dy,
        y0 + (max(r for r, _ in cells) + 1) * dy,
    )


def where_text(bounds: Bounds) -> str:
    """``x [0.100, 0.200] y [0.300, 0.400]``."""
    x0, x1, y0, y1 = bounds
    return f"x [{x0:.3f}, {x1:.3f}] y [{y0:.3f}, {y1:.3f}]"


def known_regions(known: set[Cell], grid: int) -> list[frozenset[Cell]]:
    """The known blind spots: edge-connected components of the known cells."""
    mask = np.zeros((grid, grid), dtype=bool)
    for cell in known:
        mask[cell] = True
    return [frozenset(cells) for cells in connected_regions(mask)] if known else []


def _touches(cells: frozenset[Cell], region: frozenset[Cell]) -> bool:
    return any((r + dr, c + dc) in region for r, c in cells for dr, dc in _ROOK)


_ROOK = ((1, 0), (-1, 0), (0, 1), (0, -1))


@dataclass(frozen=True)
class Change:
    """Cells whose failure rose against the baseline's same cells (the scan's accepted windows,
    edge-connected ones together).

    Attributes
    ----------
    cells : tuple of (row, col)
        The cells.
    bounds : tuple of float
        Their world bounds.
    kind : str
        ``"new"`` (touching no known blind spot), ``"grew"`` (touching one), ``"moved to"``
        (touching one whose own failure rate fell).
    p_value : float
        The smallest p-value of the scan steps that accepted its windows.
    next_to : tuple of frozenset
        The known blind spots it touches.
    fall_p : float or None
        For ``"moved to"``: the smallest p-value of a fall over those known blind spots.
    """

    cells: tuple[Cell, ...]
    bounds: Bounds
    kind: str
    p_value: float
    next_to: tuple[frozenset[Cell], ...] = ()
    fall_p: float | None = None

    def reason(self, test: str, level: float) -> str:
        """The failure reason, naming the cells, where they are and the evidence."""
        evidence = (
            f"failure rose there against the baseline's same cells: {test} p = "
            f"{self.p_value:.3g} <= Holm level {level:.3g}"
        )
        spots = " and ".join(cells_text(region) for region in self.next_to)
        where = f"cells {cells_text(self.cells)}, {where_text(self.bounds)}"
        if self.kind == "new":
            return f"new blind spot: {where} (away from every known blind spot; {evidence})"
        if self.kind == "grew":
            return f"blind spot grew: {where}, next to the known blind spot {spots} ({evidence})"
        return (
            f"blind spot moved: it now fails in {where}, next to the known blind spot {spots}, "
            f"which fails less than in the baseline (scan for a fall p = {self.fall_p:.3g}; "
            f"{evidence})"
        )


@dataclass(frozen=True)
class Findings:
    """The scan's accepted windows, read against the known blind spots.

    Attributes
    ----------
    changes : list of Change
        Cells outside the known ones where failure rose (new, grew, moved to).
    risen : dict
        ``{index of a known blind spot: smallest p-value}`` of the windows whose rise lies in it
        (inside it, or at its edge without evidence of their own outside it).
    """

    changes: list[Change]
    risen: dict[int, float]


def _risen_inside(
    everywhere: Sequence[RiseWindow],
    outside: Sequence[RiseWindow],
    regions: Sequence[frozenset[Cell]],
    known: set[Cell],
) -> dict[int, float]:
    """The known blind spots whose own cells rose: a window of the scan of every cell lies
    wholly inside one, or reaches into one with no window of the scan outside the known cells
    over its other cells (so its rise is not the neighbours')."""
    explained: set[Cell] = set().union(*(set(w.cells()) for w in outside)) if outside else set()
    risen: dict[int, float] = {}
    for window in everywhere:
        cells = set(window.cells())
        if not cells & known or (cells - known) & explained:
            continue
        for index, region in enumerate(regions):
            if region & cells:
                risen[index] = min(risen.get(index, 1.0), window.p_value)
    return risen


def find_changes(
    current: RunSummary,
    scans: tuple[Sequence[RiseWindow], Sequence[RiseWindow]],
    regions: Sequence[frozenset[Cell]],
    known: set[Cell],
    fall_p: Sequence[float],
    alpha: float,
) -> Findings:
    """Read the accepted windows of the scan of every cell and of the scan outside the known
    cells (``scans``, both at the scan's Holm level) against the known blind spots.

    The windows outside the known cells, edge-connected ones together, are the changes, each
    on its own evidence: *new* when it touches no known blind spot, else that spot *grew*, or
    *moved to* it when the spot's ``fall_p`` (from the scan for a fall) is at most ``alpha``.
    The windows of the scan of every cell tell which known blind spots rose themselves
    (:func:`_risen_inside`).
    """
    everywhere, outside = scans
    risen = _risen_inside(everywhere, outside, regions, known)
    mask = np.zeros((current.grid, current.grid), dtype=bool)
    p_of: dict[Cell, float] = {}
    for window in outside:
        for cell in window.cells():
            mask[cell] = True
            p_of[cell] = min(p_of.get(cell, 1.0), window.p_value)
    changes = []
    for component in connected_regions(mask) if outside else []:
        cells = frozenset(component)
        near = [i for i, region in enumerate(regions) if _touches(cells, region)]
        fell = [fall_p[i] for i in near if fall_p[i] <= alpha]
        kind = "new" if not near else ("moved to" if fell else "grew")
        changes.append(
            Change(
                cells=tuple(sorted(cells)),
                bounds=bounds_of(current, component),
                kind=kind,
                p_value=min(p_of[cell] for cell in cells),
                next_to=tuple(regions[i] for i in near),
                fall_p=min(fell) if fell else None,
            )
        )
    return Findings(changes, risen)


def known_status(
    region: frozenset[Cell],
    risen: bool,
    fall_p: float,
    changes: Sequence[Change],
    current: RunSummary,
    alpha: float,
) -> str:
    """``rise``, ``moved``, ``shrank``, ``gone`` or ``known`` (:class:`RegionStatus`)."""
    if risen:
        return "rise"
    if fall_p > alpha:
        return "known"
    if any(change.kind == "moved to" and region in change.next_to for change in changes):
        return "moved"
    selected: set[Cell] = set().union(*current.regions) if current.regions else set()
    return "shrank" if region & selected else "gone"
