"""Fixtures of the report tests: a synthetic run (report JSON + rollout log) written to disk.

``synthetic_*`` outcomes are Bernoulli draws from a planted failure field, not a policy's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.records import LogHeader, RolloutRecord, write_rollout_log
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.report.json_report import report_dict, write_report

WORKSPACE = Workspace(-0.3, 0.3, -0.2, 0.2)
HOT = [(1, 3), (1, 4), (2, 3), (2, 4)]


def synthetic_run(directory: Path, *, errors: int = 3) -> tuple[Path, Path, dict[str, Any]]:
    """Write ``synthetic.report.json`` and ``synthetic.rollouts.jsonl`` (7x7, planted PBS)."""
    grid = Grid(WORKSPACE, 7)
    rng = np.random.default_rng(5)
    records: list[RolloutRecord] = []
    for row, col in grid.cells():
        x0, x1, y0, y1 = grid.cell_bounds(row, col)
        rate = 0.7 if (row, col) in HOT else 0.1
        for k in range(12):
            x = float(x0 + (x1 - x0) * rng.uniform(0.01, 0.99))
            y = float(y0 + (y1 - y0) * rng.uniform(0.01, 0.99))
            failed = bool(rng.random() < rate)
            records.append(RolloutRecord(x, y, failed, seed=len(records), cell=(row, col), k=k))
    for index in range(errors):  # a few error outcomes, apart from failures
        r = records[index]
        records[index] = RolloutRecord(
            r.x, r.y, False, seed=r.seed, cell=r.cell, k=r.k, error="SimulationError: NaN in qpos"
        )
    analysis = analyze(records, grid, permutations=199, seed=0)
    report = report_dict(
        analysis,
        meta={
            "test": "test_synthetic.py::test_policy",
            "policy": "synthetic-field",
            "reproduce": "pytest test_synthetic.py --pbs-seed=0",
        },
    )
    report["verdict"] = {"passed": False, "reasons": ["significant blind spot (synthetic)"]}
    report_path = directory / "synthetic.report.json"
    log_path = directory / "synthetic.rollouts.jsonl"
    write_report(report_path, report)
    write_rollout_log(log_path, records, LogHeader(WORKSPACE, 7, 0, {"permutations": 199}))
    return report_path, log_path, report


@pytest.fixture(scope="session")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    """``(report path, log path, report dict)`` of one synthetic run (shared, read-only)."""
    return synthetic_run(tmp_path_factory.mktemp("synthetic"))
