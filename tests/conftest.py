"""Shared test doubles for the pure-core and CLI tests.

Every double is named as such: ``synthetic_*`` values are generated Bernoulli failure fields,
not outcomes of any policy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import pytest

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.workspace import Grid

SyntheticField = Callable[..., tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]]
SyntheticRecords = Callable[..., list[RolloutRecord]]


def make_synthetic_failure_field(
    rates: npt.ArrayLike, k: int, rng: np.random.Generator
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Test double: ``k`` Bernoulli rollouts per cell of an ``N x N`` grid of failure rates.

    Returns the flat cell index (``row * N + col``) and the failure label of every rollout.
    """
    grid = np.asarray(rates, dtype=np.float64)
    cells = np.repeat(np.arange(grid.size, dtype=np.int64), k)
    failed = rng.random(cells.size) < grid.ravel()[cells]
    return cells, failed


def make_synthetic_records(
    rates: npt.ArrayLike, grid: Grid, k: int, rng: np.random.Generator
) -> list[RolloutRecord]:
    """Test double: rollout records with positions uniform in each cell, Bernoulli outcomes."""
    truth = np.asarray(rates, dtype=np.float64)
    records: list[RolloutRecord] = []
    for row, col in grid.cells():
        x0, x1, y0, y1 = grid.cell_bounds(row, col)
        for index in range(k):
            # Stay clear of the cell edges so rounding can never move a point across them.
            x = float(x0 + (x1 - x0) * rng.uniform(0.01, 0.99))
            y = float(y0 + (y1 - y0) * rng.uniform(0.01, 0.99))
            failed = bool(rng.random() < truth[row, col])
            records.append(RolloutRecord(x=x, y=y, failed=failed, cell=(row, col), k=index))
    return records


@pytest.fixture
def synthetic_failure_field() -> SyntheticField:
    """Factory of synthetic per-cell Bernoulli failure fields (see
    :func:`make_synthetic_failure_field`)."""
    return make_synthetic_failure_field


@pytest.fixture
def synthetic_records() -> SyntheticRecords:
    """Factory of synthetic rollout records (see :func:`make_synthetic_records`)."""
    return make_synthetic_records


def hot_spot_rates(n: int, base: float, cells: list[tuple[int, int]], lift: float) -> np.ndarray:
    """An ``n x n`` rate grid at ``base`` with ``lift`` added on ``cells`` (a planted PBS)."""
    rates = np.full((n, n), base)
    for row, col in cells:
        rates[row, col] += lift
    return rates


@pytest.fixture
def planted_rates() -> Callable[..., np.ndarray]:
    """Factory of rate grids with a planted blind spot (see :func:`hot_spot_rates`)."""
    return hot_spot_rates
