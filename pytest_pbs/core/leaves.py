"""Cells at mixed resolution: the coarse grid and its 2 x 2 splits (a quadtree per cell).

A *leaf* is a cell at some refinement ``level`` of the ``N x N`` search grid: level 0 is the
search grid itself (the flat grid every report and contract uses), level ``l`` is the grid of
``N 2^l x N 2^l`` equal cells, and a level-``l`` leaf ``(row, col)`` lies inside the coarse
cell ``(row >> l, col >> l)``. Row 0 is the smallest y at every level (docs/method.md §2).

A :class:`Partition` says which leaves tile the workspace. It is stored as one integer per
*finest* cell (level ``depth``): the level of the leaf that holds it. The flat grid is the
partition whose finest cells are all at level 0, so code written for mixed resolutions reads an
old, flat report as its level-0 case.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.documents import LeafFieldsJson, LeafJson
from pytest_pbs.core.workspace import Grid
from pytest_pbs.errors import PbsInputError

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, order=True)
class Leaf:
    """One cell of a mixed-resolution partition.

    Attributes
    ----------
    level : int
        Refinement level (0 = the search grid; level ``l`` cells are ``2^-l`` of a coarse side).
    row, col : int
        Index in the level's ``N 2^l x N 2^l`` grid (row 0 = smallest y).
    """

    level: int
    row: int
    col: int

    def coarse(self) -> tuple[int, int]:
        """The search-grid cell ``(row, col)`` this leaf lies in."""
        return self.row >> self.level, self.col >> self.level

    def children(self) -> tuple[Leaf, Leaf, Leaf, Leaf]:
        """The four leaves of the 2 x 2 split, row-major (smallest y first)."""
        r, c, lv = 2 * self.row, 2 * self.col, self.level + 1
        return Leaf(lv, r, c), Leaf(lv, r, c + 1), Leaf(lv, r + 1, c), Leaf(lv, r + 1, c + 1)

    def bounds(self, grid: Grid) -> tuple[float, float, float, float]:
        """World ``(xmin, xmax, ymin, ymax)`` of the leaf on the search grid ``grid``."""
        return level_grid(grid, self.level).cell_bounds(self.row, self.col)

    def label(self) -> str:
        """``r2c3`` at level 0, ``L1:r5c6`` below it."""
        return (
            f"r{self.row}c{self.col}"
            if self.level == 0
            else f"L{self.level}:r{self.row}c{self.col}"
        )


def level_grid(grid: Grid, level: int) -> Grid:
    """The grid of level ``level`` below ``grid`` (``N 2^level`` cells a side)."""
    return grid if level == 0 else Grid(grid.workspace, grid.n << level)


@dataclass(frozen=True)
class Partition:
    """Leaves tiling an ``N x N`` grid, each coarse cell split to at most ``depth`` levels.

    Attributes
    ----------
    n : int
        Search grid size N.
    depth : int
        Deepest level the partition can hold (finest cells are level ``depth``).
    levels : numpy.ndarray
        ``(N 2^depth) x (N 2^depth)`` integers: the level of the leaf holding each finest cell.
    """

    n: int
    depth: int
    levels: IntArray = field(repr=False)

    @classmethod
    def flat(cls, n: int, depth: int = 0) -> Partition:
        """The unsplit grid: every leaf at level 0."""
        size = n << depth
        return cls(n, depth, np.zeros((size, size), dtype=np.int64))

    @classmethod
    def from_leaves(cls, n: int, leaves: Iterable[Leaf], depth: int | None = None) -> Partition:
        """The partition made of ``leaves``; raises when they do not tile the grid exactly."""
        items = list(leaves)
        deepest = max((leaf.level for leaf in items), default=0)
        depth = deepest if depth is None else depth
        if deepest > depth:
            raise PbsInputError(f"a leaf at level {deepest} is deeper than depth {depth}")
        size = n << depth
        levels = np.full((size, size), -1, dtype=np.int64)
        for leaf in items:
            side = n << leaf.level
            if not (0 <= leaf.row < side and 0 <= leaf.col < side and leaf.level >= 0):
                raise PbsInputError(f"leaf {leaf.label()} lies outside the {n} x {n} grid")
            span = 1 << (depth - leaf.level)
            block = levels[
                leaf.row * span : (leaf.row + 1) * span, leaf.col * span : (leaf.col + 1) * span
            ]
            if (block >= 0).any():
                raise PbsInputError(f"leaf {leaf.label()} overlaps another leaf")
            block[...] = leaf.level
        if (levels < 0).any():
            raise PbsInputError("the leaves leave part of the grid uncovered")
        return cls(n, depth, levels)

    @property
    def size(self) -> int:
        """Finest cells a side, ``N 2^depth``."""
        return self.n << self.depth

    @property
    def is_flat(self) -> bool:
        """Whether every leaf is a search-grid cell (level 0)."""
        return not bool(self.levels.any())

    def finest_leaf_index(self) -> tuple[list[Leaf], IntArray]:
        """The leaves (canonical order) and, per finest cell, the index of its leaf.

        Canonical order: by coarse cell row-major, then by ``(level, row, col)``.
        """
        size = self.size
        rows, cols = np.mgrid[0:size, 0:size]
        shift = self.depth - self.levels
        leaf_rows = rows >> shift
        leaf_cols = cols >> shift
        coarse_r = rows >> self.depth
        coarse_c = cols >> self.depth
        key = np.stack(
            [
                coarse_r.ravel(),
                coarse_c.ravel(),
                self.levels.ravel(),
                leaf_rows.ravel(),
                leaf_cols.ravel(),
            ]
        )
        unique, inverse = np.unique(key.T, axis=0, return_inverse=True)
        leaves = [Leaf(int(u[2]), int(u[3]), int(u[4])) for u in unique]
        return leaves, np.asarray(inverse, dtype=np.int64).reshape(size, size)

    def leaves(self) -> list[Leaf]:
        """The leaves in canonical order (coarse cell row-major, then level, row, col)."""
        return self.finest_leaf_index()[0]

    def split(self, leaves: Iterable[Leaf]) -> Partition:
        """This partition with each of ``leaves`` replaced by its four children."""
        levels = self.levels.copy()
        for leaf in leaves:
            if leaf.level >= self.depth:
                raise PbsInputError(f"leaf {leaf.label()} is at the deepest level {self.depth}")
            span = 1 << (self.depth - leaf.level)
            block = levels[
                leaf.row * span : (leaf.row + 1) * span, leaf.col * span : (leaf.col + 1) * span
            ]
            if not (block == leaf.level).all():
                raise PbsInputError(f"{leaf.label()} is not a leaf of the partition")
            block[...] = leaf.level + 1
        return Partition(self.n, self.depth, levels)

    def leaf_totals(self, fine: npt.ArrayLike) -> tuple[list[Leaf], FloatArray]:
        """Sum a finest-resolution array over each leaf (canonical order)."""
        leaves, index = self.finest_leaf_index()
        values = np.asarray(fine, dtype=np.float64).ravel()
        totals = np.bincount(index.ravel(), weights=values, minlength=len(leaves))
        return leaves, np.asarray(totals, dtype=np.float64)

    def render(self, leaves: Sequence[Leaf], values: npt.ArrayLike) -> FloatArray:
        """Per-leaf ``values`` painted on the finest grid (``N 2^depth`` a side)."""
        index = {leaf: i for i, leaf in enumerate(self.leaves())}
        per_leaf = np.zeros(len(index))
        given = np.asarray(values, dtype=np.float64)
        for leaf, value in zip(leaves, given, strict=True):
            per_leaf[index[leaf]] = value
        _, finest = self.finest_leaf_index()
        return per_leaf[finest]


@dataclass(frozen=True)
class LeafSelection:
    """The selection of ``refine`` at mixed resolution.

    Attributes
    ----------
    partition : Partition
        The leaves sampled by the last stage.
    leaves : list of Leaf
        All leaves, canonical order.
    counts, failures : numpy.ndarray
        Rollouts and failures per leaf.
    selected : numpy.ndarray
        Boolean per leaf.
    """

    partition: Partition
    leaves: list[Leaf]
    counts: npt.NDArray[np.int64]
    failures: npt.NDArray[np.int64]
    selected: npt.NDArray[np.bool_]

    def finest_selection(self) -> BoolArray:
        """The selection painted on the finest grid (``N 2^depth`` a side)."""
        return np.asarray(self.partition.render(self.leaves, self.selected) > 0.5)


def finest_cells(grid: Grid, depth: int, x: npt.ArrayLike, y: npt.ArrayLike) -> IntArray:
    """Flat index (row-major) of the finest cell of each point, with the grid convention."""
    ws = grid.workspace
    size = grid.n << depth
    xs = np.asarray(x, dtype=np.float64)
    ys = np.asarray(y, dtype=np.float64)
    col = np.clip(np.floor((xs - ws.xmin) / ((ws.xmax - ws.xmin) / size)), 0, size - 1)
    row = np.clip(np.floor((ys - ws.ymin) / ((ws.ymax - ws.ymin) / size)), 0, size - 1)
    return (row.astype(np.int64) * size + col.astype(np.int64)).astype(np.int64)


def finest_counts(
    grid: Grid, depth: int, x: npt.ArrayLike, y: npt.ArrayLike, failed: npt.ArrayLike
) -> tuple[IntArray, IntArray]:
    """Rollouts and failures per finest cell (``N 2^depth`` a side) of the given points."""
    size = grid.n << depth
    index = finest_cells(grid, depth, x, y)
    counts = np.bincount(index, minlength=size * size).astype(np.int64)
    fails = np.bincount(index, weights=np.asarray(failed, dtype=np.float64), minlength=size * size)
    return counts.reshape(size, size), fails.astype(np.int64).reshape(size, size)


def coarse_totals(
    fine_counts: npt.ArrayLike, fine_failures: npt.ArrayLike, depth: int
) -> tuple[IntArray, IntArray]:
    """Finest-resolution rollouts and failures summed over each search-grid cell."""
    span = 1 << depth
    n_grid = np.asarray(fine_counts, dtype=np.int64)
    c_grid = np.asarray(fine_failures, dtype=np.int64)
    n = n_grid.shape[0] // span
    return (
        n_grid.reshape(n, span, n, span).sum(axis=(1, 3)),
        c_grid.reshape(n, span, n, span).sum(axis=(1, 3)),
    )


@dataclass(frozen=True)
class LeafRegion:
    """One blind spot at mixed resolution: edge-connected selected leaves.

    Attributes
    ----------
    id : int
        1-based, by descending LLR.
    leaves : tuple of Leaf
        Its leaves (canonical order).
    bounds : tuple of float
        World ``(xmin, xmax, ymin, ymax)`` of its bounding box.
    llr : float
        LLR of the region against everything outside it (docs/method.md §3).
    p_in, p_out : float
        Failure rates inside and outside.
    n_in, failures_in : int
        Rollouts and failures inside.
    """

    id: int
    leaves: tuple[Leaf, ...]
    bounds: tuple[float, float, float, float]
    llr: float
    p_in: float
    p_out: float
    n_in: int
    failures_in: int


def leaf_regions(selection: LeafSelection, grid: Grid) -> list[LeafRegion]:
    """The selection's regions: leaves sharing an edge (at the finest level) form one region.

    Ordered by descending LLR (ties by the first leaf), numbered from 1.
    """
    from pytest_pbs.core.stats.llr import scan_llr
    from pytest_pbs.core.stats.regions import connected_regions

    _, index = selection.partition.finest_leaf_index()
    total_n = int(selection.counts.sum())
    total_c = int(selection.failures.sum())
    found: list[LeafRegion] = []
    for cells in connected_regions(selection.finest_selection()):
        members = sorted({int(index[r, c]) for r, c in cells})
        leaves = tuple(selection.leaves[i] for i in members)
        n_in = int(selection.counts[members].sum())
        c_in = int(selection.failures[members].sum())
        boxes = [leaf.bounds(grid) for leaf in leaves]
        n_out, c_out = total_n - n_in, total_c - c_in
        found.append(
            LeafRegion(
                0,
                leaves,
                (
                    min(b[0] for b in boxes),
                    max(b[1] for b in boxes),
                    min(b[2] for b in boxes),
                    max(b[3] for b in boxes),
                ),
                float(scan_llr(c_in, n_in, total_c, total_n)),
                c_in / n_in if n_in else 0.0,
                c_out / n_out if n_out else 0.0,
                n_in,
                c_in,
            )
        )
    found.sort(key=lambda region: (-region.llr, region.leaves[0]))
    return [
        LeafRegion(i + 1, r.leaves, r.bounds, r.llr, r.p_in, r.p_out, r.n_in, r.failures_in)
        for i, r in enumerate(found)
    ]


def leaves_report(selection: LeafSelection, grid: Grid) -> LeafFieldsJson:
    """The mixed-resolution fields of a report: ``resolution``, ``leaves``, ``leaf_regions``.

    ``leaves`` lists every leaf sampled (level, row, col in the level's grid, world bounds,
    n, failures, fr, selected, region); ``leaf_regions`` the regions of :func:`leaf_regions`
    with their leaves as ``[[level, row, col], ...]``. The report's ``cells`` and ``regions``
    stay the search grid's (level 0), so readers of the flat contract are unaffected.
    """
    regions = leaf_regions(selection, grid)
    region_of = {leaf: region.id for region in regions for leaf in region.leaves}
    leaves: list[LeafJson] = []
    for i, leaf in enumerate(selection.leaves):
        n = int(selection.counts[i])
        c = int(selection.failures[i])
        leaves.append(
            {
                "level": leaf.level,
                "row": leaf.row,
                "col": leaf.col,
                "bounds": [float(v) for v in leaf.bounds(grid)],
                "n": n,
                "failures": c,
                "fr": c / n if n else None,
                "selected": bool(selection.selected[i]),
                "region": region_of.get(leaf),
            }
        )
    return {
        "resolution": {
            "depth": selection.partition.depth,
            "finest_grid": selection.partition.size,
            "max_level": max((leaf.level for leaf in selection.leaves), default=0),
        },
        "leaves": leaves,
        "leaf_regions": [
            {
                "id": r.id,
                "leaves": [[leaf.level, leaf.row, leaf.col] for leaf in r.leaves],
                "bounds": [float(v) for v in r.bounds],
                "llr": r.llr,
                "p_in": r.p_in,
                "p_out": r.p_out,
                "n_in": r.n_in,
                "failures_in": r.failures_in,
            }
            for r in regions
        ],
    }


def leaves_from_report(report: Mapping[str, Any]) -> list[tuple[Leaf, dict[str, object]]]:
    """The report's leaves with their fields; a flat report's cells as level-0 leaves."""
    if report.get("leaves"):
        return [
            (Leaf(int(e["level"]), int(e["row"]), int(e["col"])), dict(e)) for e in report["leaves"]
        ]
    return [(Leaf(0, int(e["row"]), int(e["col"])), dict(e)) for e in report.get("cells") or []]
