"""From records to the run's statistics: errors, order invariance, a planted blind spot."""

from __future__ import annotations

import random

import numpy as np
import pytest

from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.stats.llr import cell_llr, set_llr
from pytest_pbs.core.stats.moran import morans_i
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.report.json_report import report_dict

GRID = Grid(Workspace(-0.3, 0.3, -0.2, 0.2), 7)
HOT = [(2, 4), (2, 5), (3, 4), (3, 5)]


@pytest.fixture
def hot_records(synthetic_records, planted_rates) -> list[RolloutRecord]:
    """Synthetic 7x7, K = 20 field: base 0.1 with a planted 2x2 blind spot at 0.75."""
    rates = planted_rates(7, 0.1, HOT, 0.65)
    return synthetic_records(rates, GRID, 20, np.random.default_rng(2024))


def test_errors_are_counted_apart(hot_records: list[RolloutRecord]) -> None:
    x, y = GRID.cell_center(0, 0)
    errors = [RolloutRecord(x, y, failed=True, error="simulator NaN") for _ in range(3)]
    errors.append(RolloutRecord(*GRID.cell_center(6, 6), failed=False, error="timeout"))
    plain = analyze(hot_records, GRID, select="top:4", permutations=49, seed=1)
    mixed = analyze(hot_records + errors, GRID, select="top:4", permutations=49, seed=1)
    assert mixed.n_errors == 4 and plain.n_errors == 0
    assert mixed.n_rollouts == plain.n_rollouts == 980
    assert mixed.failures == plain.failures
    assert mixed.cell(0, 0).n_errors == 3 and mixed.cell(6, 6).n_errors == 1
    assert mixed.cell(0, 0).n == plain.cell(0, 0).n == 20
    assert mixed.cell(0, 0).failures == plain.cell(0, 0).failures
    assert mixed.scan_p == plain.scan_p and mixed.fr == plain.fr


def test_record_order_does_not_change_the_report(hot_records: list[RolloutRecord]) -> None:
    shuffled = list(hot_records)
    random.Random(7).shuffle(shuffled)
    for select in ("significant", "top:7", "kneedle"):
        a = analyze(hot_records, GRID, select=select, permutations=199, seed=3)
        b = analyze(shuffled, GRID, select=select, permutations=199, seed=3)
        assert report_dict(a) == report_dict(b)


def test_planted_hot_spot_is_found(hot_records: list[RolloutRecord]) -> None:
    result = analyze(hot_records, GRID, select="significant", permutations=199, seed=5)
    assert result.scan_p is not None and result.scan_p <= 0.05
    assert result.regions, "no region found"
    top = result.regions[0]
    assert set(HOT) <= set(top.cells)
    assert len(top.cells) <= 9
    for cell in HOT:
        stats = result.cell(*cell)
        assert stats.selected and stats.region == top.id
    assert top.p_in > top.p_out
    # top:M on the cell LLRs finds the same four cells.
    top4 = analyze(hot_records, GRID, select="top:4", permutations=0)
    assert {(c.row, c.col) for c in top4.cells if c.selected} == set(HOT)
    assert top4.scan is None and top4.scan_p is None


def test_statistics_agree_with_their_definitions(hot_records: list[RolloutRecord]) -> None:
    result = analyze(hot_records, GRID, select="top:7", permutations=0)
    counts = np.array([[result.cell(r, c).n for c in range(7)] for r in range(7)])
    fails = np.array([[result.cell(r, c).failures for c in range(7)] for r in range(7)])
    # Counts from a direct tally of the records by the cell convention.
    tally = np.zeros((7, 7), dtype=int)
    for record in hot_records:
        tally[GRID.cell_of(record.x, record.y)] += 1
    assert np.array_equal(counts, tally) and (counts == 20).all()
    llr = cell_llr(fails, counts)
    assert [c.llr for c in result.cells] == pytest.approx(llr.ravel().tolist())
    assert result.morans_i == pytest.approx(morans_i(llr))
    selected = np.array([[result.cell(r, c).selected for c in range(7)] for r in range(7)])
    assert selected.sum() == 7
    assert result.region_llr == pytest.approx(set_llr(selected, fails, counts))
    assert result.fr == pytest.approx(fails.sum() / 980)
    for region in result.regions:
        mask = np.zeros((7, 7), dtype=bool)
        for r, c in region.cells:
            mask[r, c] = True
        assert region.p_in == pytest.approx(fails[mask].sum() / counts[mask].sum())
        assert region.p_out == pytest.approx(fails[~mask].sum() / counts[~mask].sum())
        assert region.llr == pytest.approx(set_llr(mask, fails, counts))
        x0, x1, y0, y1 = region.bounds
        for r, c in region.cells:
            bx0, bx1, by0, by1 = GRID.cell_bounds(r, c)
            assert x0 <= bx0 and bx1 <= x1 and y0 <= by0 and by1 <= y1
    llrs = [region.llr for region in result.regions]
    assert llrs == sorted(llrs, reverse=True)
    assert [region.id for region in result.regions] == list(range(1, len(llrs) + 1))
    cell = result.cell(3, 4)
    assert cell.fr == cell.failures / 20 and cell.wilson is not None
    assert cell.wilson[0] <= cell.fr <= cell.wilson[1]


def test_same_seed_reproduces_and_seed_drives_permutations(hot_records) -> None:
    a = analyze(hot_records[:300], GRID, permutations=99, seed=1)
    b = analyze(hot_records[:300], GRID, permutations=99, seed=1)
    assert report_dict(a) == report_dict(b)
    scans = {
        analyze(hot_records[:300], GRID, permutations=99, seed=s).scan.max_llr for s in range(3)
    }
    assert len(scans) == 1  # observed statistic does not depend on the seed


def test_flat_field_is_rarely_significant(synthetic_records) -> None:
    # Each flat field is a false alarm with probability alpha = 0.05 (seed 1 happens to be
    # one: a cell at 12/20); over ten fields, four or more alarms would have probability ~1e-3.
    alarms = 0
    for field_seed in range(10):
        rng = np.random.default_rng(field_seed)
        records = synthetic_records(np.full((7, 7), 0.2), GRID, 20, rng)
        result = analyze(records, GRID, permutations=99, seed=field_seed)
        assert result.scan_p is not None
        significant = result.scan_p <= 0.05
        alarms += significant
        assert bool(result.regions) == significant
    assert alarms <= 3


def test_significant_without_permutations_says_so(hot_records) -> None:
    result = analyze(hot_records, GRID, select="significant", permutations=0)
    assert not any(c.selected for c in result.cells)
    assert result.note is not None and "permutations" in result.note


def test_kneedle_without_knee_says_so() -> None:
    # Three cells with LLR > 0 in a straight line of scores: no knee.
    records = []
    for (r, c), fails in {(0, 0): 10, (0, 1): 9, (0, 2): 8}.items():
        x, y = GRID.cell_center(r, c)
        records += [RolloutRecord(x, y, failed=i < fails) for i in range(10)]
    for r, c in GRID.cells():
        if r > 0:
            x, y = GRID.cell_center(r, c)
            records += [RolloutRecord(x, y, failed=False) for _ in range(10)]
    result = analyze(records, GRID, select="kneedle", permutations=0)
    assert result.note is not None and "knee" in result.note
    assert not any(c.selected for c in result.cells)


def test_infeasible_cells_are_reported() -> None:
    records = [
        RolloutRecord(*GRID.cell_center(r, c), failed=False)
        for r, c in GRID.cells()
        if (r, c) != (0, 0)
    ]
    result = analyze(records, GRID, permutations=0, infeasible_cells=[(0, 0)])
    assert not result.cell(0, 0).feasible and result.cell(0, 0).n == 0
    assert result.cell(0, 0).fr is None and result.cell(0, 0).wilson is None
    assert all(c.feasible for c in result.cells[1:])


def test_only_errors_gives_empty_statistics() -> None:
    records = [RolloutRecord(0.0, 0.0, failed=False, error="boom")] * 5
    result = analyze(records, GRID, permutations=19)
    assert (result.n_rollouts, result.n_errors, result.fr) == (0, 5, None)
    assert result.morans_i is None and result.scan_p == 1.0 and not result.regions


def test_moran_drops_empty_and_infeasible_cells_and_has_a_p_value(hot_records) -> None:
    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 7)
    kept = [r for r in hot_records if grid.cell_of(r.x, r.y) != (6, 6)]
    result = analyze(kept, grid, seed=1, infeasible_cells=[(0, 6)])
    counts = np.array([[c.n for c in result.cells[i * 7 : i * 7 + 7]] for i in range(7)])
    used = counts > 0
    used[0, 6] = False
    llr = np.array([c.llr for c in result.cells]).reshape(7, 7)
    assert result.morans_i == pytest.approx(morans_i(llr, used))
    assert result.morans_p is not None and 0 < result.morans_p <= 1
    assert not result.cell(6, 6).selected  # a cell without rollouts is never selected


def test_report_carries_power_and_pairable_outcomes(hot_records) -> None:
    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 7)
    seeded = [
        RolloutRecord(x=r.x, y=r.y, failed=r.failed, seed=i) for i, r in enumerate(hot_records)
    ]
    report = report_dict(analyze(seeded, grid, seed=1))
    assert report["power"]["status"] in ("ok", "underpowered", "inconclusive")
    assert report["power"]["detectable_rise_2x2"] is not None
    cell = report["cells"][0]
    assert len(cell["outcomes"]) == cell["n"]
    assert sum(f for _, f in cell["outcomes"]) == cell["failures"]
    unseeded = report_dict(analyze(hot_records, grid, seed=1))
    assert "outcomes" not in unseeded["cells"][0]


def test_subset_and_margin_selections_find_the_hot_spot(hot_records) -> None:
    result = analyze(hot_records, GRID, select="significant", permutations=199, seed=5)
    chosen = {(c.row, c.col) for c in result.cells if c.selected}
    for rule in ("subset", "margin:0.2"):
        other = analyze(hot_records, GRID, select=rule, permutations=199, seed=5)
        picked = {(c.row, c.col) for c in other.cells if c.selected}
        assert picked and len(picked & chosen) >= len(chosen) // 2, rule
        assert str(other.selection) == rule
        assert report_dict(other)["selection"] == rule
    flat = analyze(hot_records, GRID, select="margin:0.2", permutations=0)
    assert not any(c.selected for c in flat.cells) and flat.note is not None


def test_moran_reports_the_one_sided_clustering_p(hot_records) -> None:
    result = analyze(hot_records, GRID, permutations=199, seed=1)
    assert result.morans_p_clustering is not None and result.morans_p is not None
    assert 0 < result.morans_p_clustering <= 1
    report = report_dict(result)
    assert report["morans_p_clustering"] == pytest.approx(result.morans_p_clustering, abs=1e-6)
