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

import numpy as np

from pytest_pbs.core.search.base import (
    BoolGrid,
    IntGrid,
    UniformFirstStrategy,
    spread_evenly,
    spread_proportional,
)
from pytest_pbs.core.search.mixture import fit_mixture
from pytest_pbs.errors import PbsInputError


class SequentialStrategy(UniformFirstStrategy):
    """Uniform first stage, then ambiguity-driven stages, then the ``mixture`` selection.

    Stage budgets are those of :class:`~pytest_pbs.core.search.base.UniformFirstStrategy`
    (``floor(first_fraction * Q)`` in stage 0, the rest split evenly). Within a stage,
    rollouts are spread in proportion to the ambiguity weights with largest-remainder rounding
    (ties by row-major index); when every weight is zero (or the model has no blind-spot
    class) the stage is spread evenly like ``uniform``.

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
