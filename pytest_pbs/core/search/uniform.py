"""``uniform``: the paper's search, ``K = Q // N^2`` seeded positions in every cell."""

from __future__ import annotations

import numpy as np

from pytest_pbs.core.search.base import BoolGrid, IntGrid, StagedStrategy, spread_evenly
from pytest_pbs.errors import PbsInputError


class UniformStrategy(StagedStrategy):
    """One stage: ``K = Q // n_feasible`` rollouts per feasible cell.

    Remainder rule: when ``Q`` is not a multiple of the number of feasible cells, the
    ``Q mod n_feasible`` leftover rollouts go one each to distinct feasible cells drawn by the
    allocation generator, so the budget is spent exactly and no region is favoured. With
    ``Q = N^2 K`` and every cell feasible this is exactly the paper's (and the plugin's) K
    positions per cell, ``k = 0 .. K - 1``.
    """

    name = "uniform"
    n_stages = 1

    def check_budget(self, n_cells: int, budget: int) -> None:
        """Need at least one rollout per cell (``Q >= N^2``)."""
        super().check_budget(n_cells, budget)
        if budget < n_cells:
            raise PbsInputError(
                f"strategy 'uniform' needs a budget of at least N^2 = {n_cells} rollouts "
                f"(one per cell), got {budget}"
            )

    def stage_counts(
        self,
        stage: int,
        budget: int,
        counts: IntGrid,
        failures: IntGrid,
        feasible: BoolGrid,
        rng: np.random.Generator,
    ) -> IntGrid:
        """``spread_evenly(Q, feasible)``."""
        self._check_stage(stage)
        return spread_evenly(budget, feasible, rng)
