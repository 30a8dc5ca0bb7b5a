"""The gate's smaller promises: a test the baseline lacks is said to be ungated (and fails
under --pbs-baseline-strict), --pbs-compare reads this machine's stored runs, and a report of
a newer layout is refused with a clear error.

Plugin runs through pytester with xdist absent, ``-n 0`` and ``-n 2``; the pbs tests are test
doubles (a synthetic failure field drawn from each rollout's seed).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from pytest_pbs.errors import PbsInputError
from pytest_pbs.report.json_report import read_report, read_reports
from pytest_pbs.results.store import RunStore, machine_id

MODES = {"no-xdist": ["-p", "no:xdist"], "n0": ["-n", "0"], "n2": ["-n", "2"]}

TWO_TESTS = """
import numpy as np
import pytest

def synthetic_outcome(p):
    return bool(np.random.default_rng(p.seed).random() < 0.15)

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=3, k=6)
def test_one(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=synthetic_outcome(p))

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=3, k=6)
def test_two(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=synthetic_outcome(p))
"""


def _text(result: pytest.RunResult) -> str:
    return "\n".join([*result.stdout.lines, *result.stderr.lines])


@pytest.fixture
def baseline_of_one(pytester: pytest.Pytester) -> Path:
    """A baseline folder holding test_one's report only."""
    pytester.makepyfile(test_pair=TWO_TESTS)
    done = pytester.runpytest_subprocess(
        "-p", "no:xdist", "--pbs-permutations=99", "-k", "test_one", "--pbs-report=base"
    )
    assert done.ret == 0, _text(done)
    return pytester.path / "base"


@pytest.mark.parametrize("mode", list(MODES))
def test_a_test_missing_from_the_baseline_is_said_to_be_ungated(
    pytester: pytest.Pytester, baseline_of_one: Path, mode: str
) -> None:
    out = pytester.path / f"rep-{mode}"
    args = [*MODES[mode], "--pbs-permutations=99", f"--pbs-baseline={baseline_of_one}"]
    result = pytester.runpytest_subprocess(*args, f"--pbs-report={out}")
    assert result.ret == 0, _text(result)
    result.stdout.fnmatch_lines(["*test_pair.py::test_two is not gated: no baseline entry*"])
    assert "test_one is not gated" not in _text(result)
    reports = read_reports(out)
    assert reports["test_pair.py::test_two"]["not_gated"] == "no baseline entry"
    assert "not_gated" not in reports["test_pair.py::test_one"]
    strict = pytester.runpytest_subprocess(*args, "--pbs-baseline-strict")
    assert strict.ret == 1, _text(strict)
    strict.stdout.fnmatch_lines(["*not gated: no baseline entry (--pbs-baseline-strict)*"])
    strict.stdout.fnmatch_lines(["*1 of 2 pbs test(s) FAILED the gate*"])


def test_the_strict_option_needs_a_baseline(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_pair=TWO_TESTS)
    result = pytester.runpytest_subprocess("-p", "no:xdist", "--pbs-baseline-strict")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*--pbs-baseline-strict needs --pbs-baseline or --pbs-compare*"])


# ---------------------------------------------------------------- --pbs-compare and machines
def _as_other_machine(entry: Path, store: Path, machine: str, number: int) -> Path:
    """A copy of a stored run as if another machine sharing the store had saved it later."""
    data = json.loads(entry.read_text())
    folder = store / machine
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{number:04d}_othercommit.json"
    data.update(id=f"{machine}/{path.stem}", machine=machine, datetime="2999-01-01T00:00:00+00:00")
    path.write_text(json.dumps(data))
    return path


@pytest.fixture
def synthetic_report(synthetic_records: Callable[..., list]) -> dict:
    """A valid report of a synthetic flat 2 x 2 run."""
    import numpy as np

    from pytest_pbs.core.analysis import analyze
    from pytest_pbs.core.workspace import Grid, Workspace
    from pytest_pbs.report.json_report import report_dict

    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 2)
    records = synthetic_records(np.full((2, 2), 0.2), grid, 4, np.random.default_rng(0))
    return report_dict(analyze(records, grid, permutations=19), meta={"test": "t"})


def test_compare_reads_this_machines_runs_unless_told_otherwise(
    tmp_path: Path, synthetic_report: dict
) -> None:
    store = RunStore(tmp_path / ".pbs")
    mine = store.save({"t": synthetic_report}, "mine")
    other = _as_other_machine(mine.path, tmp_path / ".pbs", "Other-arm64-CPython3.12", 7)
    # the latest of the whole store is the other machine's; the latest of this one is mine
    assert store.runs()[-1].path == other
    assert store.find(None).path == mine.path
    assert store.find("1").path == mine.path
    assert store.find(f"Other-arm64-CPython3.12/{other.stem}").path == other
    assert store.find(str(other)).path == other  # a file path is explicit too


def test_compare_with_only_other_machines_runs_says_how_to_pick_one(
    tmp_path: Path, synthetic_report: dict
) -> None:
    saved = RunStore(tmp_path / "scratch").save({"t": synthetic_report}, "x")
    store = tmp_path / ".pbs"
    _as_other_machine(saved.path, store, "Other-arm64-CPython3.12", 3)
    with pytest.raises(PbsInputError) as raised:
        RunStore(store).find(None)
    message = str(raised.value)
    assert f"no stored runs of this machine ({machine_id()})" in message
    assert "Other-arm64-CPython3.12/0003_othercommit" in message
    assert "<machine>/<stem>" in message


@pytest.mark.parametrize("mode", list(MODES))
def test_the_plugin_compares_with_this_machines_latest_run(
    pytester: pytest.Pytester, mode: str
) -> None:
    pytester.makepyfile(test_pair=TWO_TESTS)
    saved = pytester.runpytest_subprocess("-p", "no:xdist", "--pbs-permutations=99", "--pbs-save")
    assert saved.ret == 0, _text(saved)
    store = pytester.path / ".pbs"
    (mine,) = (store / machine_id()).glob("0001_*.json")
    _as_other_machine(mine, store, "Other-arm64-CPython3.12", 9)
    result = pytester.runpytest_subprocess(*MODES[mode], "--pbs-permutations=99", "--pbs-compare")
    assert result.ret == 0, _text(result)
    result.stdout.fnmatch_lines([f"*compared with stored run {machine_id()}/{mine.stem}*"])
    assert "Other-arm64" not in result.stdout.str()


# ---------------------------------------------------------------- report versions
def _newer(path: Path, schema_exempt: Callable[[Path], Path]) -> Path:
    report = json.loads(path.read_text())
    report["version"] = 2
    path.write_text(json.dumps(report))
    return schema_exempt(path)


def test_a_report_of_a_newer_layout_is_refused_naming_the_upgrade(
    pytester: pytest.Pytester, baseline_of_one: Path, schema_exempt: Callable[[Path], Path]
) -> None:
    (path,) = baseline_of_one.glob("*.report.json")
    _newer(path, schema_exempt)
    with pytest.raises(PbsInputError, match="layout version 2, newer than this pytest-pbs"):
        read_report(path)
    result = pytester.runpytest_subprocess(
        "-p", "no:xdist", f"--pbs-baseline={baseline_of_one}", "-k", "test_one"
    )
    assert result.ret == pytest.ExitCode.USAGE_ERROR, _text(result)
    result.stderr.fnmatch_lines(["*layout version 2, newer than this pytest-pbs reads*upgrade*"])


def test_a_stored_run_holding_a_newer_report_is_refused(
    tmp_path: Path, baseline_of_one: Path, schema_exempt: Callable[[Path], Path]
) -> None:
    (path,) = baseline_of_one.glob("*.report.json")
    report = json.loads(path.read_text())
    report["version"] = 3
    store = RunStore(tmp_path / ".pbs", warn=lambda message: None)
    saved = schema_exempt(store.save({"test_pair.py::test_one": report}).path)
    with pytest.raises(PbsInputError, match=r"test 'test_pair\.py::test_one'.*layout version 3"):
        store.find(str(saved))
