"""Workspace, grid cell convention (docs/method.md §2) and seeded positions."""

from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pytest_pbs.core.seeding import MAX_REJECTIONS, cell_positions, sample_position
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError

WS = Workspace(-0.3, 0.3, -0.2, 0.2)


def test_cell_index_convention_and_edges() -> None:
    grid = Grid(Workspace(0.0, 1.0, 0.0, 2.0), 4)  # dx = 0.25, dy = 0.5 exactly
    assert grid.cell_of(0.0, 0.0) == (0, 0)
    assert grid.cell_of(1.0, 2.0) == (3, 3)  # x = xmax goes to col N-1, y = ymax to row N-1
    assert grid.cell_of(1.0, 0.0) == (0, 3)
    assert grid.cell_of(0.25, 0.5) == (1, 1)  # a cell's lower edge belongs to it
    assert grid.cell_of(0.2499, 0.4999) == (0, 0)
    assert grid.cell_of(0.9, 0.1) == (0, 3)  # row 0 is the smallest y, col follows x
    assert grid.cell_of(0.1, 1.9) == (3, 0)
    assert grid.cell_of(-5.0, 9.0) == (3, 0)  # outside points are clipped
    assert grid.cell_bounds(0, 3) == (0.75, 1.0, 0.0, 0.5)
    assert grid.cell_center(3, 0) == (0.125, 1.75)
    assert grid.cells()[:5] == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0)]


def test_single_cell_grid() -> None:
    grid = Grid(WS, 1)
    assert grid.cell_of(0.3, 0.2) == (0, 0) and grid.cell_of(-0.3, -0.2) == (0, 0)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 12), st.floats(0, 1), st.floats(0, 1))
def test_cell_of_agrees_with_cell_bounds(n: int, u: float, v: float) -> None:
    grid = Grid(WS, n)
    x = WS.xmin + u * (WS.xmax - WS.xmin)
    y = WS.ymin + v * (WS.ymax - WS.ymin)
    row, col = grid.cell_of(x, y)
    assert 0 <= row < n and 0 <= col < n
    x0, x1, y0, y1 = grid.cell_bounds(row, col)
    slack = 1e-12
    assert x0 - slack <= x <= x1 + slack and y0 - slack <= y <= y1 + slack


@pytest.mark.parametrize(
    "bounds", [(0.3, -0.3, -0.2, 0.2), (0.0, 0.0, 0.0, 1.0), (0, 1, 1, 0), (0, float("nan"), 0, 1)]
)
def test_empty_or_inverted_workspace_is_rejected(bounds: tuple[float, ...]) -> None:
    with pytest.raises(PbsInputError):
        Workspace(*bounds)


def test_workspace_from_string_and_errors_name_the_source() -> None:
    assert Workspace.from_sequence("-0.3, 0.3,-0.2,0.2") == WS
    assert Workspace.from_sequence([-0.3, 0.3, -0.2, 0.2]) == WS
    for bad in ("1,2,3", "a,b,c,d", "0.3,-0.3,-0.2,0.2", 5):
        with pytest.raises(PbsInputError, match="from --workspace"):
            Workspace.from_sequence(bad, where="--workspace")


@pytest.mark.parametrize("n", [0, -1, True, 2.5])
def test_grid_below_one_or_not_int_is_rejected(n: object) -> None:
    with pytest.raises(PbsInputError, match="grid size"):
        Grid(WS, n)  # type: ignore[arg-type]


def test_positions_lie_inside_their_cell_and_map_back_to_it() -> None:
    grid = Grid(WS, 7)
    for row, col in grid.cells():
        x0, x1, y0, y1 = grid.cell_bounds(row, col)
        positions = cell_positions(grid, row, col, 20, run_seed=123)
        assert len(positions) == 20
        assert [p.k for p in positions] == list(range(20))
        for p in positions:
            assert x0 <= p.x <= x1 and y0 <= p.y <= y1
            assert (p.row, p.col) == (row, col) == grid.cell_of(p.x, p.y)
            assert 0 <= p.seed < 2**32


def test_same_seed_cell_k_gives_same_position_whatever_the_order() -> None:
    grid = Grid(WS, 5)
    forward = {
        (r, c, k): sample_position(grid, r, c, k, 7) for r, c in grid.cells() for k in range(4)
    }
    keys = list(forward)
    random.Random(0).shuffle(keys)
    np.random.seed(99)  # noqa: NPY002 - the global RNG must play no part
    shuffled = {key: sample_position(grid, *key, 7) for key in keys}
    assert shuffled == forward
    # Drawing a cell's positions in one call agrees with drawing them one by one.
    assert cell_positions(grid, 2, 3, 4, 7) == [forward[(2, 3, k)] for k in range(4)]
    assert cell_positions(grid, 2, 3, 2, 7, first_k=2) == [forward[(2, 3, 2)], forward[(2, 3, 3)]]


def test_positions_and_seeds_differ_across_seeds_cells_and_k() -> None:
    grid = Grid(WS, 7)
    a = sample_position(grid, 1, 1, 0, 0)
    assert a is not None
    others = [
        sample_position(grid, 1, 1, 0, 1),
        sample_position(grid, 1, 1, 1, 0),
        sample_position(grid, 1, 2, 0, 0),
        sample_position(grid, 1, 1, 0, 0, sub_run=1),
    ]
    for other in others:
        assert other is not None
        assert (other.x, other.y) != (a.x, a.y)
    assert len({a.seed, *(o.seed for o in others if o is not None)}) == 5


def test_global_rng_state_is_untouched() -> None:
    # The legacy global RNG is touched on purpose: seeding must leave it alone.
    np.random.seed(5)  # noqa: NPY002
    state = np.random.get_state()[1].copy()  # noqa: NPY002
    cell_positions(Grid(WS, 7), 3, 3, 20, 1)
    assert np.array_equal(np.random.get_state()[1], state)  # noqa: NPY002


def test_feasibility_rejection_resamples() -> None:
    grid = Grid(WS, 7)
    x0, x1, _, _ = grid.cell_bounds(3, 3)
    middle = (x0 + x1) / 2
    calls: list[tuple[float, float]] = []

    def right_half(x: float, y: float) -> bool:
        calls.append((x, y))
        return x > middle

    positions = cell_positions(grid, 3, 3, 20, 4, feasible=right_half)
    assert len(positions) == 20 and all(p.x > middle for p in positions)
    assert len(calls) > 20  # some draws were rejected and redrawn
    # Rejection changes the position, never the rollout seed.
    plain = cell_positions(grid, 3, 3, 20, 4)
    assert [p.seed for p in positions] == [p.seed for p in plain]


def test_cell_with_no_feasible_point_gives_nothing() -> None:
    grid = Grid(WS, 7)
    calls = 0

    def nowhere(x: float, y: float) -> bool:
        nonlocal calls
        calls += 1
        return False

    assert sample_position(grid, 0, 0, 0, 1, feasible=nowhere) is None
    assert calls == MAX_REJECTIONS
    assert cell_positions(grid, 0, 0, 20, 1, feasible=nowhere) == []
    # Only some positions feasible is still all-or-nothing per cell: [] rather than a partial list.
    assert cell_positions(grid, 0, 0, 5, 1, feasible=lambda x, y: False) == []
