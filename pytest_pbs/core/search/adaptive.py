"""``adaptive``: the paper's two-stage adaptive sampling baseline."""

from __future__ import annotations

import numpy as np

from pytest_pbs.core.search.base import BoolGrid, IntGrid, StagedStrategy, spread_evenly
from pytest_pbs.core.stats.llr import cell_llr
from pytest_pbs.errors import PbsInputError


class AdaptiveStrategy(StagedStrategy):
    """Two stages: ``k0 = 5`` rollouts per cell, then the rest over the top-10 cells by LLR.

    Stage 0 spends ``k0 * n_feasible`` rollouts (5 per feasible cell). Stage 1 ranks the
    feasible cells by their stage-0 ``LLR_i`` (descending, ties by row-major index; cells with
    LLR 0 fill the list when fewer than ``top`` are positive) and spreads the remaining
    ``Q - k0 * n_feasible`` rollouts over the first ``top = 10``: each gets ``rest // top`` and
    the ``rest mod top`` leftover rollouts go one each to the highest-ranked of them.
    Selection afterwards is per-cell LLR on all rollouts (``top:7`` by default).

    Parameters
    ----------
    k0
        Rollouts per cell in stage 0.
    top
        Cells that share the rest of the budget.
    """

    name = "adaptive"
    n_stages = 2

    def __init__(self, k0: int = 5, top: int = 10) -> None:
        self.k0 = k0
        self.top = top

    def check_budget(self, n_cells: int, budget: int) -> None:
        """Need ``k0`` rollouts per cell in stage 0 (``Q >= 5 N^2``)."""
        super().check_budget(n_cells, budget)
        if budget < self.k0 * n_cells:
            raise PbsInputError(
                f"strategy 'adaptive' needs a budget of at least {self.k0} x N^2 = "
                f"{self.k0 * n_cells} rollouts ({self.k0} per cell in stage 0), got {budget}"
            )

    def stage_budgets(self, n_cells: int, budget: int) -> list[int]:
        """``[k0 * n_cells, Q - k0 * n_cells]`` (``n_cells`` = feasible cells)."""
        first = min(budget, self.k0 * n_cells)
        return [first, budget - first]

    def stage_counts(
        self,
        stage: int,
        budget: int,
        counts: IntGrid,
        failures: IntGrid,
        feasible: BoolGrid,
        rng: np.random.Generator,
    ) -> IntGrid:
        """Stage 0: ``k0`` per feasible cell; stage 1: the rest over the top cells by LLR."""
        self._check_stage(stage)
        mask = np.asarray(feasible, dtype=bool)
        first, rest = self.stage_budgets(int(mask.sum()), budget)
        if stage == 0:
            return spread_evenly(first, mask, rng)
        llr = cell_llr(failures, counts).ravel()
        candidates = np.flatnonzero(mask.ravel())
        ranked = candidates[np.argsort(-llr[candidates], kind="stable")][: self.top]
        out = np.zeros(mask.size, dtype=np.int64)
        if ranked.size and rest > 0:
            base, leftover = divmod(rest, ranked.size)
            out[ranked] = base
            out[ranked[:leftover]] += 1
        return out.reshape(mask.shape)
