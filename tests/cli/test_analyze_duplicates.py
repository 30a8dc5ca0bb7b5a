"""``pytest-pbs analyze`` of logs that are not one clean run: repeated rollouts counted once
(with a warning), conflicting repeats and a refine log's bad stage refused clearly, the control
arm's error lines left out of the analysis."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.cli import main
from pytest_pbs.core.records import LogHeader, RolloutRecord, deduplicated, write_rollout_log
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError

WS = Workspace(0.0, 1.0, 0.0, 1.0)
GRID = Grid(WS, 3)


def _records() -> list[RolloutRecord]:
    """Test double: K = 4 Bernoulli rollouts per cell, with seeds, cells and k."""
    rng = np.random.default_rng(3)
    records = []
    for row, col in GRID.cells():
        x0, x1, y0, y1 = GRID.cell_bounds(row, col)
        for k in range(4):
            x, y = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
            seed = int(rng.integers(2**32))
            failed = bool(rng.random() < (0.8 if (row, col) == (1, 1) else 0.2))
            records.append(RolloutRecord(x, y, failed, seed=seed, cell=(row, col), k=k))
    return records


def _analyze(capsys: pytest.CaptureFixture[str], log: Path, out: Path) -> tuple[int, str]:
    try:
        code = main(["analyze", str(log), "--json", str(out), "--quiet", "--permutations=99"])
    except SystemExit as exc:
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


def test_repeated_rollouts_are_counted_once_with_a_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    records = _records()
    once, thrice = tmp_path / "once.jsonl", tmp_path / "thrice.jsonl"
    header = LogHeader(WS, 3, 0)
    write_rollout_log(once, records, header)
    write_rollout_log(thrice, records * 3, header)
    assert _analyze(capsys, once, tmp_path / "once.json") == (0, "")
    code, err = _analyze(capsys, thrice, tmp_path / "thrice.json")
    assert code == 0
    assert "72 repeated rollout(s)" in err and "36 rollouts analysed" in err
    first = json.loads((tmp_path / "once.json").read_text())
    again = json.loads((tmp_path / "thrice.json").read_text())
    first.pop("source"), again.pop("source")
    assert again == first and again["n_rollouts"] == 36


def test_a_repeated_rollout_with_another_outcome_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    records = _records()
    flipped = RolloutRecord(
        records[5].x, records[5].y, not records[5].failed, records[5].seed, records[5].cell, 1
    )
    log = tmp_path / "mixed.jsonl"
    write_rollout_log(log, [*records, flipped], LogHeader(WS, 3, 0))
    code, err = _analyze(capsys, log, tmp_path / "r.json")
    assert code == 2 and "Traceback" not in err
    assert "rollouts 6 and 37 are the same rollout" in err and "mixes runs" in err
    with pytest.raises(PbsInputError, match="same rollout"):
        deduplicated([*records, flipped], "here")


def test_records_without_identity_are_never_merged() -> None:
    plain = [RolloutRecord(0.5, 0.5, True), RolloutRecord(0.5, 0.5, True)]
    assert deduplicated(plain, "log") == (plain, 0)


def test_a_refine_log_with_a_non_integer_stage_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    records = _records()
    staged = [
        RolloutRecord(r.x, r.y, r.failed, r.seed, r.cell, r.k, extra={"stage": "two"} if i else {})
        for i, r in enumerate(records)
    ]
    log = tmp_path / "refine.jsonl"
    write_rollout_log(log, staged, LogHeader(WS, 3, 0, {"strategy": "refine", "k": 4}))
    code, err = _analyze(capsys, log, tmp_path / "r.json")
    assert code == 2 and "Traceback" not in err
    assert "rollout 2 has stage 'two'" in err and "integer >= 0" in err


def test_the_control_arms_error_lines_are_not_analysed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    records = _records()
    control = [
        RolloutRecord(
            r.x, r.y, False, r.seed, r.cell, r.k, error="RuntimeError: x", extra={"arm": "control"}
        )
        for r in records[:3]
    ]
    plain, tagged = tmp_path / "plain.jsonl", tmp_path / "tagged.jsonl"
    write_rollout_log(plain, records, LogHeader(WS, 3, 0))
    write_rollout_log(tagged, [*records, *control], LogHeader(WS, 3, 0))
    assert _analyze(capsys, plain, tmp_path / "a.json")[0] == 0
    assert _analyze(capsys, tagged, tmp_path / "b.json") == (0, "")
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    a.pop("source"), b.pop("source")
    assert a == b and a["n_errors"] == 0
