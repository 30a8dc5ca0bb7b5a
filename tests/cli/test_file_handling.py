"""File handling of the CLI and the store: outputs never overwrite inputs, reports are validated
on read, input kinds are told apart by their keys, the store survives concurrent saves and a
corrupt entry, and a failed write leaves nothing behind."""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pytest_pbs.cli import main
from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.files import atomic_write_text, read_json_document
from pytest_pbs.core.records import LogHeader, RolloutRecord, write_rollout_log
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.report.json_report import read_report, report_dict, write_report
from pytest_pbs.report.terminal import format_summary
from pytest_pbs.results.store import RunStore, machine_id

WS = Workspace(0.0, 1.0, 0.0, 1.0)


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """Run ``pytest-pbs`` in-process; return (exit code, stdout, stderr)."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def synthetic_records(n: int = 3, k: int = 6, seed: int = 1) -> list[RolloutRecord]:
    """Test double: ``k`` Bernoulli(0.3) rollouts per cell of an ``n x n`` grid."""
    grid = Grid(WS, n)
    rng = np.random.default_rng(seed)
    records = []
    for row, col in grid.cells():
        x0, x1, y0, y1 = grid.cell_bounds(row, col)
        for index in range(k):
            x = float(x0 + (x1 - x0) * rng.uniform(0.05, 0.95))
            y = float(y0 + (y1 - y0) * rng.uniform(0.05, 0.95))
            failed = bool(rng.random() < 0.3)
            records.append(RolloutRecord(x, y, failed, cell=(row, col), k=index))
    return records


@pytest.fixture
def log(tmp_path: Path) -> Path:
    path = tmp_path / "L.jsonl"
    write_rollout_log(path, synthetic_records(), LogHeader(WS, 3, 0, {"permutations": 99}))
    return path


@pytest.fixture
def report_file(tmp_path: Path) -> Path:
    analysis = analyze(synthetic_records(), Grid(WS, 3), permutations=99, seed=0)
    path = tmp_path / "R.report.json"
    write_report(path, report_dict(analysis, meta={"test": "t.py::test_policy"}))
    return path


# --- output onto input ---------------------------------------------------------------------


def test_analyze_refuses_to_write_its_report_onto_its_log(log: Path, capsys) -> None:
    before = log.read_bytes()
    code, _, err = run_cli(capsys, "analyze", str(log), "--json", str(log))
    assert code == 2
    assert "--json" in err and "overwrite the input" in err and str(log) in err
    assert log.read_bytes() == before


def test_analyze_refuses_a_symlink_to_its_log(log: Path, tmp_path: Path, capsys) -> None:
    link = tmp_path / "alias.json"
    link.symlink_to(log)
    before = log.read_bytes()
    code, _, err = run_cli(capsys, "analyze", str(log), "--json", str(link))
    assert code == 2 and "overwrite the input" in err
    assert log.read_bytes() == before


def test_report_refuses_html_onto_the_report(report_file: Path, capsys) -> None:
    before = report_file.read_bytes()
    code, _, err = run_cli(capsys, "report", str(report_file), "--html", str(report_file))
    assert code == 2 and "--html" in err and "overwrite the input" in err
    assert report_file.read_bytes() == before


def test_report_refuses_manifest_onto_the_log(log: Path, capsys) -> None:
    before = log.read_bytes()
    code, _, err = run_cli(capsys, "report", str(log), "--manifest", str(log))
    assert code == 2 and "--manifest" in err and "overwrite the input" in err
    assert log.read_bytes() == before


def test_report_refuses_an_output_onto_the_sibling_log(tmp_path: Path, capsys) -> None:
    records = synthetic_records()
    analysis = analyze(records, Grid(WS, 3), permutations=99, seed=0)
    write_report(tmp_path / "s.report.json", report_dict(analysis))
    sibling = tmp_path / "s.rollouts.jsonl"
    write_rollout_log(sibling, records)
    before = sibling.read_bytes()
    code, _, err = run_cli(
        capsys, "report", str(tmp_path / "s.report.json"), "--html", str(sibling)
    )
    assert code == 2 and "sibling rollout log" in err
    assert sibling.read_bytes() == before


def test_report_refuses_two_outputs_onto_one_file(log: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "same.out"
    code, _, err = run_cli(capsys, "report", str(log), "--html", str(out), "--placement", str(out))
    assert code == 2 and "name the same file" in err
    assert not out.exists()


def test_simulate_refuses_json_onto_the_truth_map(tmp_path: Path, capsys) -> None:
    truth = tmp_path / "truth.npy"
    np.save(truth, np.full((7, 7), 0.2))
    before = truth.read_bytes()
    code, _, err = run_cli(
        capsys, "simulate", "--truth", str(truth), "--repeats", "1", "--json", str(truth)
    )
    assert code == 2 and "overwrite the input" in err
    assert truth.read_bytes() == before


# --- input kind by keys, validation on read ------------------------------------------------


def test_report_reads_a_one_line_report_json_as_a_report(
    report_file: Path, tmp_path: Path, capsys, assert_schema_valid
) -> None:
    compact = tmp_path / "compact.json"  # what `jq -c . R.report.json` prints
    compact.write_text(json.dumps(json.loads(report_file.read_text())) + "\n")
    assert len(compact.read_text().splitlines()) == 1
    out = tmp_path / "compact.manifest.json"
    code, _, err = run_cli(capsys, "report", str(compact), "--manifest", str(out))
    assert code == 0, err
    assert_schema_valid(out)
    assert json.loads(out.read_text())["grid"] == 3


def test_report_reads_a_one_line_log_without_jsonl_suffix_as_a_log(tmp_path: Path, capsys) -> None:
    one = tmp_path / "one.json"
    one.write_text(json.dumps({"x": 0.5, "y": 0.5, "failed": True}) + "\n")
    out = tmp_path / "one.manifest.json"
    code, _, err = run_cli(
        capsys, "report", str(one), "--manifest", str(out), "--workspace=0,1,0,1", "--grid", "2"
    )
    assert code == 0, err
    assert json.loads(out.read_text())["grid"] == 2


MALFORMED_CELLS: dict[str, tuple[Any, str]] = {
    "row -1": (lambda c: c.update(row=-1), "cells[0].row: -1 is less than the minimum of 0"),
    "row 10": (lambda c: c.update(row=10), "cells[0].row: 10 is outside the 3 x 3 grid"),
    "string bounds": (
        lambda c: c.update(bounds=["0", "1", "0", "1"]),
        "cells[0].bounds[0]: '0' is not of type 'number'",
    ),
    "missing n": (lambda c: c.pop("n"), "cells[0]: 'n' is a required property"),
}


@pytest.mark.parametrize("case", list(MALFORMED_CELLS), ids=list(MALFORMED_CELLS))
def test_malformed_report_cells_are_rejected_on_read(
    case: str, report_file: Path, tmp_path: Path, capsys, schema_exempt
) -> None:
    edit, message = MALFORMED_CELLS[case]
    report = json.loads(report_file.read_text())
    edit(report["cells"][0])
    bad = schema_exempt(tmp_path / "bad.report.json")
    bad.write_text(json.dumps(report))
    with pytest.raises(PbsInputError) as info:
        read_report(bad)
    assert str(bad) in str(info.value) and message in str(info.value)
    for argv in (
        ["compare", str(bad), str(report_file)],
        ["report", str(bad), "--manifest", str(tmp_path / "m.json")],
    ):
        code, out, err = run_cli(capsys, *argv)
        assert code == 2, (argv, out)
        assert str(bad) in err and message in err
        assert "Traceback" not in err


def test_a_manifest_is_validated_on_read(tmp_path: Path, schema_exempt) -> None:
    from pytest_pbs.report.manifest import read_manifest

    bad = schema_exempt(tmp_path / "x.manifest.json")
    bad.write_text(json.dumps({"kind": "pytest-pbs demo-collection manifest", "version": 1}))
    with pytest.raises(
        PbsInputError, match=r"x\.manifest\.json.*missing required keys 'cells'.*'workspace'"
    ):
        read_manifest(bad)
    with pytest.raises(PbsInputError, match="manifest not found"):
        read_manifest(tmp_path / "missing.json")


def test_read_json_document_names_malformed_json(tmp_path: Path) -> None:
    bad = tmp_path / "r.json"
    bad.write_text('{"grid": 3, "fr": NaN}')
    with pytest.raises(PbsInputError, match=r"r\.json: not a readable report JSON: malformed"):
        read_json_document(bad, "report")


# --- the store ------------------------------------------------------------------------------


def _save(root: str, index: int) -> None:
    RunStore(Path(root)).save({"t": {"index": index}}, name=f"run{index}")


def _check_store(root: Path, count: int) -> None:
    files = sorted((root / machine_id()).glob("[0-9]*.json"))
    assert len(files) == count
    assert sorted(int(f.name[:4]) for f in files) == list(range(1, count + 1))
    names = {json.loads(f.read_text())["name"] for f in files}
    assert names == {f"run{i}" for i in range(count)}  # nobody overwrote anybody
    assert not list((root / machine_id()).glob("*.tmp"))
    assert not list((root / machine_id()).glob(".*.tmp"))


@pytest.mark.slow
def test_forty_concurrent_saves_in_processes(tmp_path: Path) -> None:
    context = multiprocessing.get_context("fork")
    processes = [context.Process(target=_save, args=(str(tmp_path), i)) for i in range(40)]
    for process in processes:
        process.start()
    for process in processes:
        process.join(60)
    assert [p.exitcode for p in processes] == [0] * 40
    _check_store(tmp_path, 40)


def test_forty_concurrent_saves_in_threads(tmp_path: Path) -> None:
    errors: list[BaseException] = []
    barrier = threading.Barrier(40)

    def save(index: int) -> None:
        try:
            barrier.wait()
            _save(str(tmp_path), index)
        except BaseException as exc:  # collected, asserted below
            errors.append(exc)

    threads = [threading.Thread(target=save, args=(i,)) for i in range(40)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert errors == []
    _check_store(tmp_path, 40)


def _stored_report(report_file: Path) -> dict[str, Any]:
    return {"t.py::test_policy": json.loads(report_file.read_text())}


def test_list_skips_a_corrupt_entry_with_a_warning(
    report_file: Path, tmp_path: Path, capsys, assert_schema_valid, schema_exempt
) -> None:
    store = RunStore(tmp_path / ".pbs")
    first = store.save(_stored_report(report_file), name="good")
    assert_schema_valid(first.path, "stored-run")
    corrupt = schema_exempt(first.path.with_name("0002_abc.json"))
    corrupt.write_text('{"tests": {"t": ')
    third = store.save(_stored_report(report_file), name="later")
    code, out, err = run_cli(capsys, "list", "--store", str(tmp_path / ".pbs"))
    assert code == 0
    assert first.id in out and third.id in out
    assert "0002_abc.json" not in out
    assert "warning" in err and str(corrupt) in err
    assert "Traceback" not in err


def test_invalid_stored_report_is_skipped_naming_file_and_field(
    report_file: Path, tmp_path: Path, schema_exempt
) -> None:
    store = RunStore(tmp_path / ".pbs")
    good = store.save(_stored_report(report_file))
    data = json.loads(good.path.read_text())
    data["tests"]["t.py::test_policy"]["cells"][0]["row"] = 10
    bad = schema_exempt(good.path.with_name("0002_bad.json"))
    bad.write_text(json.dumps(data))
    warned: list[str] = []
    runs = RunStore(tmp_path / ".pbs", warn=warned.append).runs()
    assert [r.path for r in runs] == [good.path]
    assert len(warned) == 1 and str(bad) in warned[0] and "cells[0].row" in warned[0]
    with pytest.raises(PbsInputError, match=r"0002_bad\.json.*outside the 3 x 3 grid"):
        RunStore(tmp_path / ".pbs").find(str(bad))  # named explicitly: an error, not a skip


def test_compare_of_a_missing_file_says_file_not_found(
    report_file: Path, tmp_path: Path, capsys
) -> None:
    store = tmp_path / ".pbs"
    code, _, err = run_cli(
        capsys, "compare", "missing.json", str(report_file), "--store", str(store)
    )
    assert code == 2
    assert "missing.json: file not found" in err
    RunStore(store).save(_stored_report(report_file))
    code, _, err = run_cli(
        capsys, "compare", "missing.json", str(report_file), "--store", str(store)
    )
    assert code == 2 and "missing.json: file not found" in err


# --- atomic writes --------------------------------------------------------------------------


def test_a_failed_write_leaves_no_temporary_file(report_file: Path) -> None:
    before = report_file.read_bytes()
    with pytest.raises(ValueError):
        write_report(report_file, {"grid": float("nan")})
    assert report_file.read_bytes() == before
    assert sorted(p.name for p in report_file.parent.iterdir()) == [report_file.name]


def test_a_log_write_failing_midway_keeps_the_old_log(log: Path) -> None:
    before = log.read_bytes()

    def records() -> Any:
        yield RolloutRecord(0.5, 0.5, True)
        raise RuntimeError("simulator died")

    with pytest.raises(RuntimeError):
        write_rollout_log(log, records())
    assert log.read_bytes() == before
    assert sorted(p.name for p in log.parent.iterdir()) == [log.name]


def test_atomic_write_keeps_the_usual_file_mode(tmp_path: Path) -> None:
    path = atomic_write_text(tmp_path / "a.txt", "x")
    plain = tmp_path / "b.txt"
    plain.write_text("x")
    assert path.read_text() == "x"
    assert os.stat(path).st_mode == os.stat(plain).st_mode


# --- the terminal summary -------------------------------------------------------------------


def test_heatmap_prints_100_percent_and_the_effective_window() -> None:
    grid = Grid(WS, 3)
    records = [
        RolloutRecord(float(x0 + 0.1), float(y0 + 0.1), (row, col) == (2, 2), cell=(row, col))
        for row, col in grid.cells()
        for x0, _, y0, _ in [grid.cell_bounds(row, col)]
        for _ in range(5)
    ]
    analysis = analyze(records, grid, max_window=50, permutations=19, seed=0)
    text = format_summary("t", analysis)
    assert "max window 3x3" in text and "50x50" not in text
    top_row = next(line for line in text.splitlines() if line.startswith("  r2"))
    assert "100" in top_row and " 99" not in top_row


def test_exclusive_creation_never_replaces_an_existing_file(tmp_path: Path) -> None:
    from pytest_pbs.core.files import create_text_exclusively

    path = create_text_exclusively(tmp_path / "0001_a.json", "first")
    with pytest.raises(FileExistsError):
        create_text_exclusively(path, "second")
    assert path.read_text() == "first"
    assert [p.name for p in tmp_path.iterdir()] == ["0001_a.json"]


def test_report_writes_the_manifest_without_matplotlib(
    report_file: Path, tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A lean machine (no ``report`` extra): ``--manifest`` works; a picture asked says the extra.

    The report names a stored top view, which only the pictures need.
    """
    report = json.loads(report_file.read_text())
    report["top_view"] = {"file": "R.topview.png", "extent": [0.0, 1.0, 0.0, 1.0]}
    report_file.write_text(json.dumps(report))
    (tmp_path / "R.topview.png").write_bytes(b"\x89PNG\r\n\x1a\n")  # never decoded here
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    manifest = tmp_path / "m.manifest.json"
    code, _, err = run_cli(capsys, "report", str(report_file), "--manifest", str(manifest))
    assert code == 0, err
    assert read_json_document(manifest, "manifest")["kind"] == "pytest-pbs demo-collection manifest"
    manifest.unlink()
    page = tmp_path / "p.html"
    code, _, err = run_cli(
        capsys, "report", str(report_file), "--manifest", str(manifest), "--html", str(page)
    )
    assert code == 2 and "pip install 'pytest-pbs[report]'" in err
    assert manifest.is_file() and not page.exists()  # the data first, then the picture
