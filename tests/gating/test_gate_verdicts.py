"""What the baseline gate says: grown, moved, new and shrunk blind spots, one verdict whose
reasons never contradict each other, missing cells, a baseline whose scan missed a spot."""

from __future__ import annotations

import numpy as np
import pytest

from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.gate import RunSummary, gate_against_baseline
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import PbsSettings
from pytest_pbs.report.json_report import report_dict
from pytest_pbs.results.evaluation import CellPayloads, evaluate
from pytest_pbs.run.cell import PbsCell

GRID = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 7)
KNOWN = {(1, 1), (1, 2), (2, 1), (2, 2)}


def synthetic_summary(
    field: np.ndarray, run_seed: int, rng: np.random.Generator, missing: set | None = None
) -> RunSummary:
    """Test double: K = 20 Bernoulli rollouts per cell of a 7x7 failure field, analysed."""
    records = [
        RolloutRecord(
            x=(c + 0.5) / 7,
            y=(r + 0.5) / 7,
            failed=bool(rng.random() < field[r, c]),
            seed=run_seed * 100_000 + (r * 7 + c) * 20 + k,
            cell=(r, c),
            k=k,
        )
        for r in range(7)
        for c in range(7)
        for k in range(20)
        if (r, c) not in (missing or set())
    ]
    report = report_dict(analyze(records, GRID, seed=run_seed, permutations=999))
    return RunSummary.from_report(report, f"run {run_seed}")


def _field(**spots: float) -> np.ndarray:
    field = np.full((7, 7), 0.15)
    field[1:3, 1:3] = 0.55
    return field


def _pair(after: np.ndarray, seed: int = 0) -> tuple[RunSummary, RunSummary]:
    rng = np.random.default_rng(seed)
    before = synthetic_summary(_field(), 1, rng)
    assert set().union(*before.windows) >= KNOWN, "the baseline must know its blind spot"
    return before, synthetic_summary(after, 2, rng)


def test_a_grown_blind_spot_fails_naming_the_grown_cells() -> None:
    after = _field()
    after[1:3, 3:5] = 0.75
    before, now = _pair(after, seed=10)
    gate = gate_against_baseline(now, before)
    assert not gate.passed
    grew = [r for r in gate.regions if r.status == "grew"]
    assert len(grew) == 1 and {(1, 3), (2, 4)} <= set(grew[0].cells)
    assert not set(grew[0].cells) & KNOWN and set(grew[0].next_to) == KNOWN
    assert gate.reasons[0].startswith("blind spot grew: cells ")
    assert "r1c3" in gate.reasons[0] and " x [" in gate.reasons[0]
    assert not any("global FR rise" in r or r.startswith("new") for r in gate.reasons)


def test_a_new_blind_spot_is_not_also_a_global_rise() -> None:
    after = _field()
    after[4:6, 4:6] = 0.8
    before, now = _pair(after, seed=1)
    gate = gate_against_baseline(now, before)
    assert gate.reasons and gate.reasons[0].startswith("new blind spot: cells ")
    assert not any("global FR rise" in r for r in gate.reasons), gate.reasons
    assert gate.global_change is not None and gate.global_change.p_adjusted > 0.05


def test_a_blind_spot_that_moved_says_so() -> None:
    after = np.full((7, 7), 0.15)
    after[1:3, 3:5] = 0.75
    before, now = _pair(after, seed=2)
    gate = gate_against_baseline(now, before)
    assert not gate.passed
    assert gate.reasons[0].startswith("blind spot moved: it now fails in cells ")
    assert [r.status for r in gate.regions if set(r.cells) == KNOWN] == ["moved"]


def test_a_shrunk_blind_spot_passes_with_a_note() -> None:
    after = _field()
    after[1:3, 1] = 0.02
    before, now = _pair(after, seed=3)
    gate = gate_against_baseline(now, before)
    assert gate.passed, gate.reasons
    assert [r.status for r in gate.regions] == ["shrank"]
    assert gate.notes and "shrank" in gate.notes[0]


def test_a_rise_inside_the_known_spot_is_one_reason() -> None:
    after = _field()
    after[1:3, 1:3] = 0.97
    before, now = _pair(after, seed=4)
    gate = gate_against_baseline(now, before)
    assert [r.status for r in gate.regions] == ["rise"]
    assert len(gate.reasons) == 1 and "inside the known blind spot" in gate.reasons[0]


def test_worse_everywhere_is_a_global_rise_only() -> None:
    before, now = _pair(_field() + 0.2, seed=5)
    gate = gate_against_baseline(now, before)
    assert len(gate.reasons) == 1 and "across the map" in gate.reasons[0]


def test_a_spot_the_baseline_missed_is_not_new_when_unchanged() -> None:
    # Both runs fail the same way; only the current run's scan found the spot.
    counts = np.full((7, 7), 3)
    counts[4:6, 4:6] = 9
    base = _report(counts, windows=[])
    now = _report(counts, windows=[(4, 4, 2, 2)])
    gate = gate_against_baseline(
        RunSummary.from_report(now, "now"), RunSummary.from_report(base, "base")
    )
    assert gate.passed and not gate.regions


def _report(failures: np.ndarray, windows: list, n: int = 20, missing=()) -> dict:
    grid = failures.shape[0]
    return {
        "grid": grid,
        "workspace": [0, 1, 0, 1],
        "seed": int(failures.sum()) + len(windows),
        "cells": [
            {
                "row": r,
                "col": c,
                "n": 0 if (r, c) in missing else n,
                "failures": 0 if (r, c) in missing else int(failures[r, c]),
            }
            for r in range(grid)
            for c in range(grid)
        ],
        "regions": [
            {
                "cells": [[r + i, c + j] for i in range(h) for j in range(w)],
                "bounds": [0, 0.1, 0, 0.1],
            }
            for r, c, h, w in windows
        ],
        "scan": {
            "permutations": 999,
            "max_window": 3,
            "windows": [{"row": r, "col": c, "height": h, "width": w} for r, c, h, w in windows],
        },
    }


def test_cells_either_run_lacks_carry_no_evidence() -> None:
    base_counts = np.full((7, 7), 3)
    now_counts = base_counts.copy()
    now_counts[0, :] = 18  # where the baseline did not run
    missing = {(0, c) for c in range(7)}
    gate = gate_against_baseline(
        RunSummary.from_report(_report(now_counts, []), "now"),
        RunSummary.from_report(_report(base_counts, [], missing=missing), "base"),
    )
    assert gate.passed and gate.new_p == 1.0


def test_the_gate_is_deterministic_and_refuses_too_few_permutations() -> None:
    after = _field()
    after[1:3, 3:5] = 0.6
    before, now = _pair(after, seed=6)
    assert gate_against_baseline(now, before) == gate_against_baseline(now, before)
    assert gate_against_baseline(now, before).permutations >= 20 * 3 / 0.05 - 1
    with pytest.raises(PbsInputError, match="smallest Holm level"):
        gate_against_baseline(now, before, permutations=49)


def test_a_broken_set_up_gives_no_blind_spot_reason() -> None:
    settings = PbsSettings(Workspace(0.0, 1.0, 0.0, 1.0), grid=3, k=10, seed=3, permutations=99)
    cells = {}
    for row in range(3):
        for col in range(3):
            cell = PbsCell(row, col, settings, "t.py::test_x")
            for position in cell.positions:
                if position.k % 2:
                    cell.record(position, failed=False, error="simulator crashed")
                else:
                    cell.record(position, failed=(row, col) == (0, 0))
            cells[(row, col)] = cell.payload(with_top_view=False, n_demos=4)
    result = evaluate(CellPayloads("t.py::test_x", cells), max_error_rate=0.1)
    assert len(result.verdict.reasons) == 1
    assert "no blind-spot verdict" in result.verdict.reasons[0]


def test_the_early_decision_against_a_baseline_reasons() -> None:
    from pytest_pbs.results.gating import Baseline, baseline_early_stop_reason

    look = {"stage": 3, "statistic": 5.2, "reject_boundary": 3.9, "alpha_spent": 0.017}
    section = {"against": "base", "stages": 10, "alpha": 0.05, "looks": [look]}
    failed = {**section, "stopped_at": 3, "decision": "fail", "strongest": {"cells": [[1, 3]]}}
    assert "strongest rise in cells r1c3" in (baseline_early_stop_reason(failed) or "")
    assert baseline_early_stop_reason({**section, "stopped_at": 3, "decision": "pass"}) is None
    unsettled = baseline_early_stop_reason({**section, "stopped_at": None, "decision": None})
    assert unsettled is not None and "did not settle: 1 of 10 stages" in unsettled
    one = Baseline({"grid": 7}, "a")
    assert Baseline.of([one]) is one and one.members == (one,)
    family = Baseline.of([one, Baseline({"grid": 7}, "b")])
    assert len(family.members) == 2 and family.source.startswith("a family of 2 runs")
