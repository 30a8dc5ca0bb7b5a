"""The terminal lines of a test with factors say when some level combinations did not run."""

from __future__ import annotations

import numpy as np

from pytest_pbs.core.factor_analysis import LevelRun, analyze_factors
from pytest_pbs.core.factors import parse_factors
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.report.factors import factor_summary_lines, factors_dict

GRID = Grid(Workspace(0, 1, 0, 1), 2)


def _run(level: str, rng: np.random.Generator) -> LevelRun:
    """Test double: Bernoulli(0.2) rollouts in every cell of a 2 x 2 grid."""
    records = []
    for row, col in GRID.cells():
        x0, x1, y0, y1 = GRID.cell_bounds(row, col)
        for _ in range(6):
            x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
            records.append(RolloutRecord(x=x, y=y, failed=bool(rng.random() < 0.2)))
    return LevelRun({"d": level}, tuple(records), f"t.py::t[d={level}]")


def _lines(levels: list[str]) -> list[str]:
    specs = parse_factors({"d": ["a", "b", "c"]}, "test")
    rng = np.random.default_rng(0)
    runs = [_run(level, rng) for level in levels]
    analysis = analyze_factors(runs, specs, GRID, permutations=99, seed=0)
    combinations = [
        {
            "levels": r.levels,
            "key": r.key,
            "n_rollouts": 24,
            "fr": 0.2,
            "scan_p": None,
            "passed": True,
        }
        for r in runs
    ]
    doc = factors_dict(analysis, test="t.py::t", combinations=combinations, settings={})
    return factor_summary_lines(doc)


def test_a_group_missing_combinations_says_so() -> None:
    expected = (
        "  only 1 of 3 level combinations ran: a level without rollouts is compared with nothing"
    )
    assert expected in _lines(["a"])


def test_a_full_group_has_no_such_line() -> None:
    assert not any("level combinations ran" in line for line in _lines(["a", "b", "c"]))
