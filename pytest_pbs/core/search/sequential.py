"""``sequential``: spend the budget where a cell's class is ambiguous, select by ``mixture``.

Beyond the paper (docs/method.md §4, "anything better"). Stage 0 is a uniform search with half
the budget. Each later stage refits the two-class binomial mixture of
:func:`~pytest_pbs.core.search.mixture.fit_mixture` (background ``p0``, blind spot ``p1``) on
everything seen so far and gives its rollouts to the cells in proportion to how unsure the
model is about their class: weight ``min(r_i, 1 - r_i)`` with ``r_i`` the cell's posterior
probability of the blind-spot class. Cells that are clearly background or clearly blind spot
get nothing more; boundary and noisy cells get the rest. The final selection is ``mixture``
(size adapts to the data, gated by a permutation test) unless the caller asks for another rule.
"""

from __future__ import annotations

import math

import numpy as np

from pytest_pbs.core.search.base import (
    BoolGrid,
    IntGrid,
    StagedStrategy,
    spread_evenly,
    spread_proportional,
)
from pytest_pbs.core.search.mixture import fit_mixture
from pytest_pbs.errors import PbsInputError


class SequentialStrategy(StagedStrategy):
    """Uniform first stage, then ambiguity-driven stages, then the ``mixture`` selection.

    Stage budgets: stage 0 gets ``floor(first_fraction * Q)``; the rest is split evenly over
    the ``n_stages - 1`` later stages, the leftover ``r`` rollouts one each to the first ``r``
    of them. Within a stage, rollouts are spread in proportion to the ambiguity weights with
    largest-remainder rounding (ties by row-major index); when every weight is zero (or the
    model has no blind-spot class) the stage is spread evenly like ``uniform``.

    Parameters
    ----------
    n_stages
        Number of stages (>= 2).
    first_fraction
        Share of the budget spent uniformly in stage 0.
    """

    name = "sequential"
    default_select = "mixture"

    def __init__(self, n_stages: int = 4, first_fraction: float = 0.5) -> None:
        if n_stages < 2 or not 0.0 < first_fraction < 1.0:
            raise PbsInputError(
                "sequential strategy needs n_stages >= 2 and 0 < first_fraction < 1, got "
                f"{n_stages}, {first_fraction}"
            )
        self.n_stages = n_stages
        self.first_fraction = first_fraction

    def check_budget(self, n_cells: int, budget: int) -> None:
        """Stage 0 needs at least one rollout per cell."""
        super().check_budget(n_cells, budget)
        if math.floor(self.first_fraction * budget) < n_cells:
            need = math.ceil(n_cells / self.first_fraction)
            raise PbsInputError(
                f"strategy 'sequential' needs a budget of at least {need} rollouts (one per "
                f"cell of N^2 = {n_cells} in its uniform first stage), got {budget}"
            )

    def stage_budgets(self, n_cells: int, budget: int) -> list[int]:
        """``[floor(first_fraction * Q), rest split evenly over the later stages]``."""
        first = math.floor(self.first_fraction * budget)
        base, leftover = divmod(budget - first, self.n_stages - 1)
        return [first] + [base + (1 if s < leftover else 0) for s in range(self.n_stages - 1)]

    def stage_counts(
        self,
        stage: int,
        budget: int,
        counts: IntGrid,
        failures: IntGrid,
        feasible: BoolGrid,
        rng: np.random.Generator,
    ) -> IntGrid:
        """Stage 0 uniform; later stages in proportion to :meth:`ambiguity`."""
        self._check_stage(stage)
        mask = np.asarray(feasible, dtype=bool)
        size = self.stage_budgets(int(mask.sum()), budget)[stage]
        if stage == 0:
            return spread_evenly(size, mask, rng)
        weights = np.where(mask, self.ambiguity(counts, failures), 0.0)
        if not weights.sum() > 1e-12:
            return spread_evenly(size, mask, rng)
        return spread_proportional(size, weights)

    @staticmethod
    def ambiguity(counts: IntGrid, failures: IntGrid) -> np.ndarray:
        """Per-cell weight ``min(r, 1 - r)``, ``r`` the blind-spot posterior of the mixture.

        All zeros when there is nothing to fit (no rollouts, no failures, or no contrast).
        """
        fit = fit_mixture(counts, failures)
        if fit is None:
            return np.zeros(np.shape(counts))
        return np.minimum(fit.posterior, 1.0 - fit.posterior)
