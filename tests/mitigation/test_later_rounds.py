"""Later mitigation rounds under ``--later-rounds-select`` (the paper's rounds protocol).

After a successful round the re-evaluation usually has no significant region left, so the
default loop stops; with ``later_rounds_select="kneedle"`` round 2 targets the Kneedle cells
of that run instead. The run here is a test double with planted outcomes: one cell fails 3 of
10 rollouts, every third other cell 1 of 10, weak enough that the scan finds nothing (p 0.25).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.records import LogHeader, RolloutRecord, write_rollout_log
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.mitigation import loop
from pytest_pbs.report.json_report import read_report, report_dict, write_report
from pytest_pbs.report.manifest import read_manifest

WORKSPACE = Workspace(-0.3, 0.3, -0.2, 0.2)
WEAK = (2, 4)
STEM = "weak"


def _before_run(directory: Path) -> list[RolloutRecord]:
    """A finished 'before' run in ``directory``: report (default selection) and rollout log."""
    grid = Grid(WORKSPACE, 5)
    rng = np.random.default_rng(11)
    records: list[RolloutRecord] = []
    for index, (row, col) in enumerate(grid.cells()):
        x0, x1, y0, y1 = grid.cell_bounds(row, col)
        for k in range(10):
            failed = k < 3 if (row, col) == WEAK else (index % 3 == 0 and k == 0)
            x, y = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
            records.append(RolloutRecord(x, y, failed, seed=len(records), cell=(row, col), k=k))
    directory.mkdir(parents=True)
    analysis = analyze(records, grid, permutations=199, seed=3)
    write_report(directory / f"{STEM}.report.json", report_dict(analysis, meta={}))
    header = LogHeader(WORKSPACE, 5, 3, {"permutations": 199})
    write_rollout_log(directory / f"{STEM}.rollouts.jsonl", records, header)
    return records


def _settings(out: Path, rule: str | None) -> loop.LoopSettings:
    return loop.LoopSettings(
        test="unused", policy=out / "unused", out=out, demos=12, later_rounds_select=rule
    )


def test_round_two_targets_the_kneedle_cells_of_an_insignificant_run(tmp_path: Path) -> None:
    before_dir = tmp_path / "mitigation" / "round1" / "after"
    records = _before_run(before_dir)
    before = read_report(before_dir / f"{STEM}.report.json")
    assert before["regions"] == [], "the double must leave nothing significant"

    target, manifest = loop._target(_settings(tmp_path, "kneedle"), 2, before, before_dir)

    expected = analyze(records, Grid(WORKSPACE, 5), select="kneedle", permutations=199, seed=3)
    expected_cells = sorted(tuple(c) for region in expected.regions for c in region.cells)
    got_cells = sorted(tuple(c) for region in target["regions"] for c in region["cells"])
    assert got_cells == expected_cells and WEAK in got_cells
    assert target["scan_p"] == pytest.approx(before["scan_p"])  # same seed, same permutations
    assert manifest.parent == tmp_path / "mitigation" / "round2" / "target"
    positions = read_manifest(manifest)["positions"]
    assert len(positions) == 12
    assert {tuple(p["cell"]) for p in positions} <= set(got_cells)


def test_without_a_rule_and_in_round_one_the_run_itself_is_the_target(tmp_path: Path) -> None:
    before_dir = tmp_path / "before"
    _before_run(before_dir)
    before = read_report(before_dir / f"{STEM}.report.json")
    same = before_dir / f"{STEM}.manifest.json"
    assert loop._target(_settings(tmp_path, None), 2, before, before_dir) == (before, same)
    assert loop._target(_settings(tmp_path, "kneedle"), 1, before, before_dir) == (before, same)
    assert not (tmp_path / "mitigation").exists()


def test_a_bad_rule_is_refused_before_anything_runs(tmp_path: Path) -> None:
    with pytest.raises(PbsInputError, match=r"'kneedel' from --later-rounds-select"):
        _settings(tmp_path, "kneedel")
