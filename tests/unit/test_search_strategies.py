"""Allocation of every search strategy: counts, budget, positions, determinism, registry."""

from __future__ import annotations

import numpy as np
import pytest

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.search import STRATEGIES, SearchStrategy, get_strategy
from pytest_pbs.core.search.adaptive import AdaptiveStrategy
from pytest_pbs.core.search.base import (
    allocation_rng,
    counts_from_records,
    spread_evenly,
    spread_proportional,
)
from pytest_pbs.core.search.sequential import SequentialStrategy
from pytest_pbs.core.seeding import Position, cell_positions
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError

GRID = Grid(Workspace(-0.3, 0.3, -0.2, 0.2), 7)


def synthetic_outcomes(positions: list[Position], hot: set[tuple[int, int]]) -> list[RolloutRecord]:
    """Test double: deterministic outcomes, failing 80% in ``hot`` cells and 10% elsewhere."""
    records = []
    for p in positions:
        rate = 0.8 if (p.row, p.col) in hot else 0.1
        failed = (p.seed % 1000) / 1000 < rate
        records.append(RolloutRecord(x=p.x, y=p.y, failed=failed, seed=p.seed, cell=(p.row, p.col)))
    return records


def run_all_stages(
    strategy: SearchStrategy, budget: int, seed: int, feasible=None
) -> list[list[Position]]:
    hot = {(2, 3), (2, 4), (3, 3)}
    stages: list[list[Position]] = []
    records: list[RolloutRecord] = []
    for stage in range(strategy.n_stages):
        positions = strategy.allocate(GRID, budget, stage, records, seed, feasible)
        stages.append(positions)
        records = records + synthetic_outcomes(positions, hot)
    return stages


def per_cell(positions: list[Position]) -> np.ndarray:
    counts = np.zeros((GRID.n, GRID.n), dtype=int)
    for p in positions:
        counts[p.row, p.col] += 1
    return counts


@pytest.mark.parametrize("name", list(STRATEGIES))
@pytest.mark.parametrize("budget", [980, 1003])
def test_budget_is_spent_exactly(name: str, budget: int) -> None:
    strategy = get_strategy(name)
    stages = run_all_stages(strategy, budget, seed=3)
    assert sum(len(s) for s in stages) == budget
    assert [len(s) for s in stages] == strategy.stage_budgets(GRID.n_cells, budget)


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_positions_lie_in_their_cells_and_are_feasible(name: str) -> None:
    def feasible(x: float, y: float) -> bool:
        return not (x > 0.2 and y > 0.1)  # test double: an obstacle in one corner

    strategy = get_strategy(name)
    for positions in run_all_stages(strategy, 980, seed=5, feasible=feasible):
        for p in positions:
            assert GRID.cell_of(p.x, p.y) == (p.row, p.col)
            x0, x1, y0, y1 = GRID.cell_bounds(p.row, p.col)
            assert x0 <= p.x <= x1 and y0 <= p.y <= y1
            assert feasible(p.x, p.y)


def test_infeasible_cells_get_no_rollouts_and_the_budget_moves_elsewhere() -> None:
    _, x1, _, y1 = GRID.cell_bounds(0, 0)

    def feasible(x: float, y: float) -> bool:
        return not (x < x1 and y < y1)  # test double: cell (0, 0) is fully blocked

    positions = get_strategy("uniform").allocate(GRID, 980, 0, [], 1, feasible)
    counts = per_cell(positions)
    assert counts[0, 0] == 0
    assert counts.sum() == 980
    assert set(np.unique(counts[counts > 0])) <= {20, 21}


def test_uniform_is_the_plugins_k_positions_per_cell() -> None:
    positions = get_strategy("uniform").allocate(GRID, 49 * 20, 0, [], 11)
    counts = per_cell(positions)
    assert (counts == 20).all()
    expected = [p for r, c in GRID.cells() for p in cell_positions(GRID, r, c, 20, 11)]
    assert positions == expected


def test_uniform_remainder_goes_to_distinct_random_cells() -> None:
    counts = per_cell(get_strategy("uniform").allocate(GRID, 49 * 20 + 5, 0, [], 2))
    assert sorted(counts.ravel().tolist()) == [20] * 44 + [21] * 5


def test_uniform_rejects_budget_below_one_per_cell() -> None:
    with pytest.raises(PbsInputError, match="at least N\\^2 = 49"):
        get_strategy("uniform").allocate(GRID, 48, 0, [], 0)


def test_random_counts_are_multinomial_like() -> None:
    counts = per_cell(get_strategy("random").allocate(GRID, 980, 0, [], 4))
    assert counts.sum() == 980
    assert counts.std() > 0  # not a uniform allocation
    assert 5 <= counts.mean() <= 35


def test_adaptive_gives_five_per_cell_then_the_rest_to_the_top_ten() -> None:
    strategy = AdaptiveStrategy()
    first, second = run_all_stages(strategy, 980, seed=8)
    assert (per_cell(first) == 5).all()
    second_counts = per_cell(second)
    assert np.count_nonzero(second_counts) == 10
    assert second_counts.sum() == 735
    assert sorted(second_counts[second_counts > 0].tolist()) == [73] * 5 + [74] * 5
    assert second_counts[2, 3] > 0 and second_counts[2, 4] > 0 and second_counts[3, 3] > 0


def test_adaptive_second_stage_follows_llr_ranking() -> None:
    strategy = AdaptiveStrategy()
    counts = np.full((7, 7), 5)
    failures = np.zeros((7, 7), dtype=int)
    failures[6, 6] = 5
    failures[0, 0] = 4
    out = strategy.stage_counts(
        1, 980, counts, failures, np.ones((7, 7), bool), allocation_rng(0, 1)
    )
    # 735 over 10 cells: 73 each, the 5 leftovers to the five highest ranked.
    assert out[6, 6] == 74 and out[0, 0] == 74
    assert out.sum() == 735


def test_adaptive_rejects_small_budget() -> None:
    with pytest.raises(PbsInputError, match="at least 5 x N\\^2 = 245"):
        AdaptiveStrategy().check_budget(49, 200)


def test_sequential_spends_later_stages_on_ambiguous_cells() -> None:
    strategy = SequentialStrategy()
    stages = run_all_stages(strategy, 980, seed=9)
    assert (per_cell(stages[0]) == 10).all()
    later = sum(per_cell(s) for s in stages[1:])
    # Clear background cells (most of the grid) get little or nothing more.
    assert np.count_nonzero(later) < 49
    assert strategy.stage_budgets(49, 980) == [490, 164, 163, 163]


def test_sequential_rejects_small_budget() -> None:
    with pytest.raises(PbsInputError, match="at least 98 rollouts"):
        SequentialStrategy().check_budget(49, 97)


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_same_seed_same_positions(name: str) -> None:
    strategy = get_strategy(name)
    assert run_all_stages(strategy, 980, seed=21) == run_all_stages(strategy, 980, seed=21)
    assert run_all_stages(strategy, 980, seed=21) != run_all_stages(strategy, 980, seed=22)


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_allocation_is_independent_of_record_order(name: str) -> None:
    strategy = get_strategy(name)
    stage0 = strategy.allocate(GRID, 980, 0, [], 13)
    records = synthetic_outcomes(stage0, {(1, 1), (1, 2)})
    if strategy.n_stages == 1:
        return
    forward = strategy.allocate(GRID, 980, 1, records, 13)
    shuffled = list(records)
    np.random.default_rng(0).shuffle(shuffled)
    assert strategy.allocate(GRID, 980, 1, shuffled, 13) == forward
    # Planning stage 1 twice, or after planning another stage, gives the same positions.
    strategy.allocate(GRID, 980, 0, [], 99)
    assert strategy.allocate(GRID, 980, 1, records, 13) == forward


def test_later_stages_draw_positions_independent_of_stage_zero() -> None:
    strategy = AdaptiveStrategy()
    first, second = run_all_stages(strategy, 980, seed=1)
    assert not {(p.x, p.y) for p in first} & {(p.x, p.y) for p in second}


def test_error_records_are_ignored() -> None:
    records = [
        RolloutRecord(x=0.0, y=0.0, failed=True),
        RolloutRecord(x=0.0, y=0.0, failed=True, error="boom"),
    ]
    counts, failures = counts_from_records(records, GRID)
    assert counts.sum() == 1 and failures.sum() == 1


def test_bad_stage_is_rejected() -> None:
    with pytest.raises(PbsInputError, match=r"stages 0\.\.0"):
        get_strategy("uniform").allocate(GRID, 980, 1, [], 0)


def test_registry_names_valid_strategies() -> None:
    with pytest.raises(PbsInputError, match="uniform, random, adaptive, sequential"):
        get_strategy("bogus", "--pbs-strategy")
    for name in STRATEGIES:
        strategy = get_strategy(name.upper())
        assert isinstance(strategy, SearchStrategy)
        assert strategy.name == name


def test_spread_helpers() -> None:
    mask = np.ones((2, 2), dtype=bool)
    assert spread_evenly(7, mask, np.random.default_rng(0)).sum() == 7
    out = spread_proportional(10, np.array([[1.0, 1.0], [2.0, 0.0]]))
    assert out.tolist() == [[3, 2], [5, 0]]
    assert spread_proportional(5, np.zeros((2, 2))).sum() == 0


@pytest.mark.parametrize("rule", ["subset", "margin:0.2"])
def test_every_selection_rule_reaches_the_strategies_as_analyze_applies_it(rule: str) -> None:
    """A strategy's selection (simulate's) is the rule asked for, not a silent `significant`:
    the same counts give analyze's cells."""
    from pytest_pbs.core.search.base import apply_rule
    from pytest_pbs.core.stats.margin import margin_selection
    from pytest_pbs.core.stats.subsets import subset_scan

    rng = np.random.default_rng(3)
    counts = np.full((7, 7), 20)
    p = np.full((7, 7), 0.1)
    p[1:3, 1:3] = 0.6
    p[2:5, 2] = 0.6  # an L: not a window
    failures = rng.binomial(counts, p)
    selected = apply_rule(counts, failures, rule, np.random.default_rng(5), permutations=99)
    if rule == "subset":
        expected = subset_scan(
            counts, failures, permutations=99, alpha=0.05, rng=np.random.default_rng(5)
        ).selected
    else:
        expected = margin_selection(counts, failures, 0.2, gate=True)
    assert selected.any()
    assert (selected == expected).all()
    significant = apply_rule(counts, failures, "significant", np.random.default_rng(5))
    assert not (selected == significant).all()
