"""Mixed-resolution leaves and the ``refine`` strategy: pure checks against brute force."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage, stats

from pytest_pbs.core.leaves import (
    Leaf,
    LeafSelection,
    Partition,
    finest_counts,
    leaf_regions,
    leaves_from_report,
    leaves_report,
)
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.search import get_strategy
from pytest_pbs.core.search.refine import (
    RefineStrategy,
    capped_proportional,
    side_ambiguity,
)
from pytest_pbs.core.seeding import sample_position
from pytest_pbs.core.strategy_eval import simulate
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError

GRID = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 7)


def synthetic_failure_probability(x: float, y: float) -> float:
    """Test double: a rectangle whose edges cut through the 7 x 7 cells."""
    return 0.8 if (0.27 <= x <= 0.6 and 0.33 <= y <= 0.62) else 0.1


def _run_stage(strategy, stage, records, seed=3):
    positions = strategy.allocate(GRID, 490, stage, records, seed)
    out = []
    for p in positions:
        rng = np.random.default_rng(p.seed)
        failed = bool(rng.random() < synthetic_failure_probability(p.x, p.y))
        extra = {"stage": stage} if stage else {}
        out.append(RolloutRecord(p.x, p.y, failed, seed=p.seed, k=p.k, extra=extra))
    return positions, out


def test_flat_partition_is_the_search_grid():
    flat = Partition.flat(7, depth=2)
    leaves = flat.leaves()
    assert leaves == [Leaf(0, r, c) for r in range(7) for c in range(7)]
    assert flat.is_flat and flat.size == 28


def test_split_and_from_leaves_round_trip():
    part = Partition.flat(3, depth=2).split([Leaf(0, 1, 1)])
    part = part.split([Leaf(1, 2, 3)])
    leaves = part.leaves()
    assert len(leaves) == 9 - 1 + 4 - 1 + 4
    assert Partition.from_leaves(3, leaves, depth=2).levels.tolist() == part.levels.tolist()
    with pytest.raises(PbsInputError, match="not a leaf"):
        part.split([Leaf(0, 1, 1)])
    with pytest.raises(PbsInputError, match="uncovered"):
        Partition.from_leaves(3, leaves[1:], depth=2)
    with pytest.raises(PbsInputError, match="overlaps"):
        Partition.from_leaves(3, [*leaves, Leaf(0, 1, 1)], depth=2)


def test_leaf_totals_match_brute_force():
    rng = np.random.default_rng(1)
    part = Partition.flat(4, depth=2).split([Leaf(0, 0, 0), Leaf(0, 3, 2)]).split([Leaf(1, 1, 1)])
    x, y = rng.random(500), rng.random(500)
    failed = rng.random(500) < 0.3
    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 4)
    counts, _ = finest_counts(grid, 2, x, y, failed)
    leaves, totals = part.leaf_totals(counts)
    for leaf, total in zip(leaves, totals, strict=True):
        x0, x1, y0, y1 = leaf.bounds(grid)
        inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        assert total == inside.sum(), leaf


def test_side_ambiguity_is_the_jeffreys_posterior_tail():
    n = np.array([0, 5, 10, 40])
    c = np.array([0, 1, 5, 30])
    got = side_ambiguity(n, c, 0.4)
    tail = stats.beta(c + 0.5, n - c + 0.5).cdf(0.4)
    assert np.allclose(got, np.minimum(tail, 1 - tail))
    assert got[0] == pytest.approx(
        min(stats.beta(0.5, 0.5).cdf(0.4), 1 - stats.beta(0.5, 0.5).cdf(0.4))
    )


@pytest.mark.parametrize("total", [0, 1, 17, 300])
def test_capped_proportional_spends_the_total_within_the_cap(total):
    weights = np.array([10.0, 1.0, 1.0, 0.0, 0.5])
    out = capped_proportional(total, weights, cap=2.0)
    assert out.sum() == total
    assert out[3] == 0
    if total:
        assert out.max() <= np.ceil(2.0 * total / 4) + 1


def test_stage_zero_is_uniform_and_budgets_add_up():
    strategy = RefineStrategy()
    assert sum(strategy.stage_budgets(49, 980)) == 980
    positions, _ = _run_stage(strategy, 0, [])
    uniform = get_strategy("uniform").allocate(GRID, 196, 0, [], 3)
    assert [(p.x, p.y, p.seed) for p in positions] == [(p.x, p.y, p.seed) for p in uniform]


def test_later_stages_sample_inside_leaves_and_do_not_depend_on_record_order():
    strategy = RefineStrategy()
    _, records = _run_stage(strategy, 0, [])
    positions, _ = _run_stage(strategy, 1, records)
    assert len(positions) == strategy.stage_budgets(49, 490)[1]
    shuffled = list(records)
    np.random.default_rng(0).shuffle(shuffled)
    again = strategy.allocate(GRID, 490, 1, shuffled, 3)
    assert again == positions
    # each coarse cell numbers its positions 0.. (one test item per cell)
    by_cell: dict[tuple[int, int], list[int]] = {}
    for p in positions:
        assert GRID.cell_of(p.x, p.y) == (p.row, p.col)
        by_cell.setdefault((p.row, p.col), []).append(p.k)
    assert all(ks == list(range(len(ks))) for ks in by_cell.values())
    # the positions are the leaves' own seeded draws
    plan = strategy.replay(GRID, 490, 1, records, 3, np.ones((7, 7), dtype=bool))
    assert {leaf.level for leaf in plan.leaves} == {1}
    fine = Grid(GRID.workspace, 14)
    expected = sorted(
        (d.x, d.y, d.seed)
        for leaf, count in zip(plan.leaves, plan.counts, strict=True)
        for d in (
            sample_position(fine, leaf.row, leaf.col, j, 3, sub_run=1, level=1)
            for j in range(int(count))
        )
        if d is not None
    )
    assert sorted((p.x, p.y, p.seed) for p in positions) == expected
    # only some cells are split (the boundary), not the whole grid
    split = {leaf.coarse() for leaf in plan.leaves}
    assert 0 < len(split) < 49


def test_level_zero_positions_keep_their_entropy():
    a = sample_position(GRID, 2, 3, 4, 11, sub_run=2)
    b = sample_position(GRID, 2, 3, 4, 11, sub_run=2, level=0)
    c = sample_position(GRID, 2, 3, 4, 11, sub_run=2, level=1)
    assert a == b and a != c


def test_leaf_regions_are_the_connected_components_of_the_finest_selection():
    part = Partition.flat(4, depth=1).split([Leaf(0, 1, 1), Leaf(0, 2, 2)])
    leaves = part.leaves()
    rng = np.random.default_rng(5)
    counts = rng.integers(1, 10, len(leaves))
    failures = np.minimum(counts, rng.integers(0, 10, len(leaves)))
    selected = rng.random(len(leaves)) < 0.4
    selection = LeafSelection(part, leaves, counts, failures, selected)
    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 4)
    regions = leaf_regions(selection, grid)
    _, n_components = ndimage.label(selection.finest_selection())
    assert len(regions) == n_components
    assert sorted(leaf for r in regions for leaf in r.leaves) == sorted(
        leaf for leaf, s in zip(leaves, selected, strict=True) if s
    )
    report = leaves_report(selection, grid)
    assert [leaf for leaf, _ in leaves_from_report(report)] == leaves
    flat = leaves_from_report({"cells": [{"row": 0, "col": 1}]})
    assert flat[0][0] == Leaf(0, 0, 1)


def test_refine_beats_the_grid_on_a_map_whose_edges_cut_cells():
    truth = np.full((14, 14), 0.15)
    truth[5:10, 3:8] = 0.75  # 5 x 5 fine cells: no 7 x 7 selection matches it
    common = {"budget": 980, "delta": 0.2, "repeats": 8, "seed": 0, "permutations": 99}
    refine = simulate(truth, RefineStrategy(), GRID, **common)
    uniform = simulate(truth, get_strategy("uniform"), GRID, select="mixture", **common)
    assert refine.f1.mean() > uniform.f1.mean() + 0.05
    assert refine.f1.mean() > 0.85


def test_depth_two_splits_again_and_keeps_every_rollout():
    from pytest_pbs.core.strategy_eval import simulate_refined_search

    truth = np.full((28, 28), 0.1)
    truth[9:20, 5:17] = 0.8  # edges on the 28 x 28 grid, inside 14 x 14 cells
    strategy = RefineStrategy(depth=2, n_stages=4)
    partition, fine_n, _ = simulate_refined_search(truth, strategy, GRID, 980, seed=0, repeat=0)
    levels = {leaf.level for leaf in partition.leaves()}
    assert levels == {0, 1, 2}
    assert fine_n.sum() == 980
