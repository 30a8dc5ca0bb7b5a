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

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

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
