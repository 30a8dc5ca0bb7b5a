"""``pytest-pbs trials`` and ``pytest-pbs real`` end to end on a synthetic map, and the strict
CSV check (every bad row named with file, line and value)."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.cli import main
from pytest_pbs.core import real_trials
from pytest_pbs.core.files import read_json_document
from pytest_pbs.core.records import RolloutRecord, read_rollout_log
from pytest_pbs.errors import PbsInputError


def synthetic_plan(n: int = 10) -> real_trials.TrialPlan:
    """Test double: a plan drawn from a synthetic 3 x 3 map whose centre cell is the region."""
    records = [
        RolloutRecord(
            x=c / 3 + 0.1,
            y=r / 3 + 0.1,
            failed=(r, c) == (1, 1) and k % 2 == 0,
            seed=100 * (3 * r + c) + k,
            cell=(r, c),
            k=k,
        )
        for r in range(3)
        for c in range(3)
        for k in range(8)
    ]
    report = {
        "grid": 3,
        "workspace": [0, 1, 0, 1],
        "n_rollouts": 72,
        "fr": 4 / 72,
        "regions": [{"cells": [[1, 1]]}],
    }
    return real_trials.build_plan(report, records, total=n, seed=1)


@pytest.fixture
def synthetic_report(tmp_path: Path) -> Path:
    """Test double: a 5 x 5 map with a 2 x 2 blind spot at 0.8 on a 0.05 background, K = 12,
    analysed by ``pytest-pbs analyze`` into ``map.report.json`` beside ``map.rollouts.jsonl``."""
    rng = np.random.default_rng(4)
    lines = [{"header": {"grid": 5, "workspace": [0, 1, 0, 1], "seed": 3}}]
    for row in range(5):
        for col in range(5):
            rate = 0.8 if row in (1, 2) and col in (1, 2) else 0.05
            for k in range(12):
                x, y = (col + rng.random()) / 5, (row + rng.random()) / 5
                seed = int(rng.integers(0, 2**32))
                failed = bool(rng.random() < rate)
                lines.append(
                    {"x": x, "y": y, "failed": failed, "seed": seed, "cell": [row, col], "k": k}
                )
    log = tmp_path / "map.rollouts.jsonl"
    log.write_text("".join(json.dumps(obj) + "\n" for obj in lines))
    report = tmp_path / "map.report.json"
    assert main(["analyze", str(log), "--permutations", "199", "--json", str(report)]) == 0
    return report


def _fill(folder: Path, outcome_of: dict[str, str]) -> Path:
    path = folder / "trials.csv"
    rows = list(csv.reader(path.open()))
    for row in rows[1:]:
        row[2] = outcome_of.get(row[0], "")
    with path.open("w", newline="") as stream:
        csv.writer(stream, lineterminator="\n").writerows(rows)
    return path


@pytest.mark.slow
def test_trials_then_real(
    synthetic_report: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sheet"
    assert main(["trials", str(tmp_path), "--n", "24", "--out", str(out), "--seed", "2"]) == 0
    for name in ("trials.sheet.html", "trials.placement.png", "trials.csv", "trials.plan.json"):
        assert (out / name).is_file()
    plan = real_trials.read_plan(out / "trials.plan.json")
    assert len(plan.trials) == 24
    assert [t.id for t in plan.trials] == [f"T{i:02d}" for i in range(1, 25)]
    assert len({t.code for t in plan.trials}) == 24
    sheet = (out / "trials.sheet.html").read_text()
    assert "region" not in sheet and "sim_failed" not in sheet  # the sheet stays blind
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", sheet)
    assert not re.search(r"r[0-9]c[0-9]", text)  # nor names cells
    # every trial is a rollout of the log, with its position, seed and outcome
    _, records = read_rollout_log(tmp_path / "map.rollouts.jsonl")
    by_seed = {r.seed: r for r in records}
    for trial in plan.trials:
        record = by_seed[trial.seed]
        assert (record.x, record.y, record.cell, record.failed) == (
            trial.x,
            trial.y,
            trial.cell,
            trial.sim_failed,
        )
        assert (trial.stratum == "region") == (trial.cell in plan.region_cells)
    # the "robot" agrees with the simulation but for three trials; two trials not run yet
    outcomes = {t.id: str(int(t.sim_failed)) for t in plan.trials}
    for flip in ("T03", "T09", "T15"):
        outcomes[flip] = str(1 - int(outcomes[flip]))
    del outcomes["T20"], outcomes["T21"]
    filled = _fill(out, outcomes)
    capsys.readouterr()
    result = tmp_path / "real.json"
    html = tmp_path / "real.html"
    argv = ["real", str(synthetic_report), str(filled), "--json", str(result), "--html", str(html)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "real trials: CONFIRMED" in printed and "pending (no outcome yet): 2" in printed
    document = read_json_document(result, "real-results")
    assert document["verdict"] == "confirmed"
    assert document["pending"] == ["T20", "T21"]
    assert document["strata"]["region"]["done"] + document["strata"]["outside"]["done"] == 22
    assert 'id="real-panel"' in html.read_text()
    # two REPORT CSV pairs (policies or rounds): their agreement is added
    assert (
        main(["real", str(synthetic_report), str(filled), str(synthetic_report), str(filled)]) == 0
    )
    assert "across 2 reports: Pearson r = None, MMRV = 0.0" in capsys.readouterr().out
    assert main(["real", str(synthetic_report)]) == 2
    assert "give REPORT CSV pairs" in capsys.readouterr().err
    # the same sheet again would replace filled outcomes: refused without --force
    assert main(["trials", str(synthetic_report), "--n", "24", "--out", str(out)]) == 2
    assert "already holds outcomes" in capsys.readouterr().err


def test_bad_rows_are_each_named() -> None:
    plan = synthetic_plan()
    first, second = plan.trials[0], plan.trials[1]
    text = (
        "trial_id,code,outcome,note\n"
        f"{first.id},{first.code},1,ok\n"
        "T77,ABCD,0,\n"
        f"{second.id},{second.code},yes,\n"
        f"{first.id},{first.code},0,again\n"
        f"{plan.trials[2].id},WRNG,0,\n"
    )
    with pytest.raises(PbsInputError) as caught:
        real_trials.parse_outcomes(text, plan, "t.csv")
    message = str(caught.value)
    assert "4 bad row(s)" in message
    assert "t.csv:3: unknown trial id 'T77'" in message
    assert f"t.csv:4: outcome 'yes' of trial {second.id} must be 1 (failed)" in message
    assert f"t.csv:5: trial {first.id} appears again (first at line 2)" in message
    assert f"t.csv:6: code 'WRNG' is not trial {plan.trials[2].id}'s code" in message
    saved = "\ufefftrial_id,code,outcome,note\r\n" + f"{first.id},{first.code},1,\r\n"
    (parsed,) = real_trials.parse_outcomes(saved, plan, "excel.csv")
    assert parsed.failed is True and parsed.line == 2
    with pytest.raises(PbsInputError, match="lacks outcome"):
        real_trials.parse_outcomes("trial_id,result\nT01,1\n", plan, "t.csv")


def test_the_plan_is_reproducible_and_stratified() -> None:
    plan = synthetic_plan(8)
    assert plan == synthetic_plan(8)
    assert plan.sim_counts == {"region": (8, 4), "outside": (64, 0)}
    # Neyman's split at the planning rates 0.5 and 0.1 (0 raised to the floor): 0.5 / 0.8 of 8
    assert sum(t.stratum == "region" for t in plan.trials) == 5
    assert all((t.stratum == "region") == (t.cell == (1, 1)) for t in plan.trials)
    with pytest.raises(PbsInputError, match="only 8 simulated rollouts"):
        synthetic_plan(40)


@pytest.mark.slow
def test_real_refuses_a_plan_of_another_report(
    synthetic_report: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sheet"
    assert main(["trials", str(synthetic_report), "--n", "10", "--out", str(out)]) == 0
    other = json.loads(synthetic_report.read_text())
    other["n_rollouts"] += 1
    moved = tmp_path / "other" / "other.report.json"
    moved.parent.mkdir()
    moved.write_text(json.dumps(other))
    capsys.readouterr()
    assert main(["real", str(moved), str(out / "trials.csv")]) == 2
    assert "drawn from another report" in capsys.readouterr().err


@pytest.mark.slow
def test_trials_needs_a_blind_spot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = [{"header": {"grid": 3, "workspace": [0, 1, 0, 1], "seed": 1}}]
    for k in range(90):
        lines.append(
            {
                "x": (k % 9) / 9 + 0.01,
                "y": (k // 9) / 10 + 0.01,
                "failed": False,
                "seed": k,
                "cell": [(k // 9) * 3 // 10, (k % 9) // 3],
                "k": k,
            }
        )
    log = tmp_path / "flat.rollouts.jsonl"
    log.write_text("".join(json.dumps(obj) + "\n" for obj in lines))
    report = tmp_path / "flat.report.json"
    assert main(["analyze", str(log), "--permutations", "99", "--json", str(report)]) == 0
    capsys.readouterr()
    assert main(["trials", str(report)]) == 2
    assert "no blind spot" in capsys.readouterr().err
