"""``random``: full-region random sampling, ``Q`` positions uniform over the workspace."""

from __future__ import annotations

import numpy as np

from pytest_pbs.core.search.base import BoolGrid, IntGrid, StagedStrategy


class RandomStrategy(StagedStrategy):
    """One stage: ``Q`` positions uniform over Omega, then per-cell LLR (top-M by default).

    A position uniform over the (equal-cell) grid is a uniformly drawn cell and a uniform point
    in it, so the per-cell counts are one multinomial draw ``Multinomial(Q, 1/n_feasible)``
    over the feasible cells; :meth:`allocate` then draws the points inside each cell. With a
    feasibility test, infeasible points are rejected inside their cell, so a cell's share does
    not shrink with its infeasible area (uniform over the feasible cells, not exactly over the
    feasible area).
    """

    name = "random"
    n_stages = 1

    def stage_counts(
        self,
        stage: int,
        budget: int,
        counts: IntGrid,
        failures: IntGrid,
        feasible: BoolGrid,
        rng: np.random.Generator,
    ) -> IntGrid:
        """One multinomial draw of ``Q`` rollouts over the feasible cells."""
        self._check_stage(stage)
        mask = np.asarray(feasible, dtype=bool)
        out = np.zeros(mask.shape, dtype=np.int64)
        cells = np.flatnonzero(mask)
        if cells.size:
            drawn = rng.multinomial(budget, np.full(cells.size, 1.0 / cells.size))
            out.ravel()[cells] = drawn
        return out
