"""Search strategies: how a rollout budget is spent over the grid (docs/method.md §4).

One module per strategy behind the :class:`~pytest_pbs.core.search.base.SearchStrategy`
protocol; :func:`get_strategy` is the registry the plugin (``--pbs-strategy``) and
``pytest-pbs simulate --strategy`` share.
"""

from __future__ import annotations

from collections.abc import Callable

from pytest_pbs.core.search.adaptive import AdaptiveStrategy
from pytest_pbs.core.search.base import (
    SearchStrategy,
    StagedStrategy,
    allocation_rng,
    counts_from_records,
)
from pytest_pbs.core.search.mixture import MixtureFit, MixtureResult, fit_mixture, select_mixture
from pytest_pbs.core.search.random_sampling import RandomStrategy
from pytest_pbs.core.search.refine import RefineStrategy
from pytest_pbs.core.search.sequential import SequentialStrategy
from pytest_pbs.core.search.uniform import UniformStrategy
from pytest_pbs.errors import PbsInputError

#: Registry: name -> factory of a strategy with its default parameters.
STRATEGIES: dict[str, Callable[[], StagedStrategy]] = {
    "uniform": UniformStrategy,
    "random": RandomStrategy,
    "adaptive": AdaptiveStrategy,
    "sequential": SequentialStrategy,
    "refine": RefineStrategy,
}


def get_strategy(name: str, where: str = "--strategy") -> StagedStrategy:
    """The strategy registered as ``name`` (case-insensitive).

    Raises
    ------
    PbsInputError
        For an unknown name; the message names ``where`` and the valid names.
    """
    key = str(name).strip().lower()
    if key not in STRATEGIES:
        raise PbsInputError(
            f"unknown search strategy {name!r} from {where}: expected one of "
            + ", ".join(STRATEGIES)
        )
    return STRATEGIES[key]()


__all__ = [
    "STRATEGIES",
    "AdaptiveStrategy",
    "MixtureFit",
    "MixtureResult",
    "RandomStrategy",
    "RefineStrategy",
    "SearchStrategy",
    "SequentialStrategy",
    "StagedStrategy",
    "UniformStrategy",
    "allocation_rng",
    "counts_from_records",
    "fit_mixture",
    "get_strategy",
    "select_mixture",
]
