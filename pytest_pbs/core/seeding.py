"""Seeded distractor positions (docs/method.md §2).

Every rollout's seed and position derive from ``(run seed, row, col, k)`` through
:class:`numpy.random.SeedSequence`, never from a process-global RNG, so the positions a cell
gets do not depend on the worker that runs it or on the test order.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pytest_pbs.core.workspace import Grid

#: A feasibility test ``(x, y) -> bool`` supplied by the scene.
Feasibility = Callable[[float, float], bool]

#: How many uniform draws a position may reject before its cell is declared infeasible.
MAX_REJECTIONS = 200


@dataclass(frozen=True)
class Position:
    """One distractor placement and the seed of the rollout run from it.

    Attributes
    ----------
    x, y : float
        World-frame position of the distractor (metres).
    seed : int
        Seed for the rollout (scene reset and policy), a 32-bit unsigned integer.
    k : int
        Index of this position within its cell (0-based).
    row, col : int
        The cell the position was drawn in.
    """

    x: float
    y: float
    seed: int
    k: int = 0
    row: int = 0
    col: int = 0


def sample_position(
    grid: Grid,
    row: int,
    col: int,
    k: int,
    run_seed: int,
    feasible: Feasibility | None = None,
    sub_run: int = 0,
    level: int = 0,
) -> Position | None:
    """Draw position ``k`` of cell ``(row, col)``: uniform in the cell, rejecting infeasible points.

    Parameters
    ----------
    grid
        The search grid.
    row, col
        The cell.
    k
        Index of the position within the cell.
    run_seed
        Seed of the whole run.
    feasible
        Scene feasibility test; ``None`` accepts every point.
    sub_run
        Distinguishes independent draws for the same ``(cell, k)``, e.g. the second stage of an
        adaptive strategy; 0 for the plain uniform search.
    level
        Refinement level of the cell (``grid`` is then the level's grid, see
        :mod:`pytest_pbs.core.leaves`); 0 for the search grid, whose entropy it leaves as it was.

    Returns
    -------
    Position or None
        ``None`` when :data:`MAX_REJECTIONS` draws were all infeasible.
    """
    entropy = [run_seed, row, col, k] if sub_run == 0 else [run_seed, row, col, k, sub_run]
    if level:
        entropy.append(level)
    seq = np.random.SeedSequence(entropy)
    position_seq, rollout_seq = seq.spawn(2)
    rng = np.random.default_rng(position_seq)
    x0, x1, y0, y1 = grid.cell_bounds(row, col)
    seed = int(rollout_seq.generate_state(1, dtype=np.uint32)[0])
    for _ in range(MAX_REJECTIONS):
        x = float(rng.uniform(x0, x1))
        y = float(rng.uniform(y0, y1))
        if feasible is None or feasible(x, y):
            return Position(x=x, y=y, seed=seed, k=k, row=row, col=col)
    return None


def cell_positions(
    grid: Grid,
    row: int,
    col: int,
    k: int,
    run_seed: int,
    feasible: Feasibility | None = None,
    first_k: int = 0,
    sub_run: int = 0,
) -> list[Position]:
    """The ``k`` seeded positions of cell ``(row, col)``; empty if the cell has no feasible point.

    Parameters
    ----------
    grid, row, col, run_seed, feasible, sub_run
        As for :func:`sample_position`.
    k
        Number of positions.
    first_k
        Index of the first position (positions ``first_k .. first_k + k - 1`` are drawn).
    """
    positions: list[Position] = []
    for index in range(first_k, first_k + k):
        position = sample_position(grid, row, col, index, run_seed, feasible, sub_run)
        if position is None:
            return []
        positions.append(position)
    return positions
