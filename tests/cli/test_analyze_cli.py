"""``pytest-pbs analyze`` in-process through ``cli.main`` and once as a console script."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.cli import main
from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.records import LogHeader, RolloutRecord, write_rollout_log
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.report.json_report import report_dict

WS = Workspace(-0.3, 0.3, -0.2, 0.2)
GRID = Grid(WS, 7)
HOT = [(4, 1), (4, 2), (5, 1), (5, 2)]

TOP_LEVEL = {
    "grid",
    "workspace",
    "n_rollouts",
    "fr",
    "morans_i",
    "region_llr",
    "scan_p",
    "max_window",
    "selection",
    "cells",
    "regions",
}
CELL_KEYS = {"row", "col", "n", "failures", "fr", "llr", "selected", "region"}
REGION_KEYS = {"id", "cells", "bounds", "llr", "p_in", "p_out"}


@pytest.fixture
def records(synthetic_records, planted_rates) -> list[RolloutRecord]:
    """Synthetic 7x7, K = 20 rollouts with a planted 2x2 blind spot."""
    rates = planted_rates(7, 0.1, HOT, 0.6)
    return synthetic_records(rates, GRID, 20, np.random.default_rng(99))


@pytest.fixture
def log(tmp_path: Path, records: list[RolloutRecord]) -> Path:
    """A headerless rollout log of :func:`records`."""
    path = tmp_path / "rollouts.jsonl"
    write_rollout_log(path, records)
    return path


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """Run ``pytest-pbs`` in-process; return (exit code, stdout, stderr)."""
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse usage errors
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def test_analyze_writes_the_contract_report(
    tmp_path: Path, log: Path, capsys, assert_schema_valid
) -> None:
    out_path = tmp_path / "report.json"
    code, out, err = run_cli(
        capsys,
        "analyze",
        str(log),
        "--grid",
        "7",
        "--workspace=-0.3,0.3,-0.2,0.2",
        "--permutations",
        "199",
        "--json",
        str(out_path),
    )
    assert code == 0, err
    assert "Traceback" not in err
    assert_schema_valid(out_path)
    assert_schema_valid(log)
    report = json.loads(out_path.read_text())
    assert set(report) >= TOP_LEVEL
    assert report["grid"] == 7 and report["workspace"] == [-0.3, 0.3, -0.2, 0.2]
    assert report["n_rollouts"] == 980 and report["selection"] == "significant"
    assert report["max_window"] == 3 and 0 < report["scan_p"] <= 0.05
    assert len(report["cells"]) == 49
    for cell in report["cells"]:
        assert set(cell) >= CELL_KEYS
    assert report["regions"]
    for region in report["regions"]:
        assert set(region) >= REGION_KEYS
        assert len(region["bounds"]) == 4
    assert {tuple(c) for c in report["regions"][0]["cells"]} >= set(HOT)
    assert str(out_path) in out


def test_report_equals_the_library_analysis(
    tmp_path: Path, log: Path, records, capsys, assert_schema_valid
) -> None:
    out_path = tmp_path / "report.json"
    code, _, err = run_cli(
        capsys,
        "analyze",
        str(log),
        "--grid",
        "7",
        "--workspace=-0.3,0.3,-0.2,0.2",
        "--select",
        "top:5",
        "--max-window",
        "2",
        "--alpha",
        "0.1",
        "--permutations",
        "99",
        "--seed",
        "4",
        "--json",
        str(out_path),
        "--quiet",
    )
    assert code == 0, err
    expected = report_dict(
        analyze(records, GRID, select="top:5", max_window=2, alpha=0.1, permutations=99, seed=4)
    )
    assert_schema_valid(out_path)
    report = json.loads(out_path.read_text())
    assert {k: v for k, v in report.items() if k != "source"} == expected


def test_header_reproduces_settings(tmp_path: Path, records, capsys, assert_schema_valid) -> None:
    header = LogHeader(
        WS,
        grid=5,
        seed=17,
        meta={
            "select": "top:3",
            "max_window": 2,
            "permutations": 49,
            "alpha": 0.1,
            "test": "test_x.py::test_policy",
        },
    )
    path = tmp_path / "with_header.jsonl"
    write_rollout_log(path, records, header)
    out_path = tmp_path / "report.json"
    code, _, err = run_cli(capsys, "analyze", str(path), "--json", str(out_path), "--quiet")
    assert code == 0, err
    assert_schema_valid(out_path)
    report = json.loads(out_path.read_text())
    expected = report_dict(
        analyze(
            records, Grid(WS, 5), select="top:3", max_window=2, alpha=0.1, permutations=49, seed=17
        )
    )
    assert report["test"] == "test_x.py::test_policy"
    assert {k: v for k, v in report.items() if k not in ("source", "test")} == expected
    # A flag given on the command line wins over the header.
    code, _, err = run_cli(
        capsys, "analyze", str(path), "--grid", "7", "--json", str(out_path), "--quiet"
    )
    assert code == 0, err
    assert json.loads(out_path.read_text())["grid"] == 7


def test_without_workspace_uses_the_bounding_box(
    tmp_path: Path, capsys, assert_schema_valid
) -> None:
    path = tmp_path / "box.jsonl"
    write_rollout_log(
        path,
        [
            RolloutRecord(0.0, 1.0, False),
            RolloutRecord(2.0, 3.0, True),
            RolloutRecord(1.0, 2.0, True),
        ],
    )
    out_path = tmp_path / "r.json"
    code, _, err = run_cli(
        capsys,
        "analyze",
        str(path),
        "--grid",
        "2",
        "--permutations",
        "0",
        "--select",
        "top:1",
        "--json",
        str(out_path),
    )
    assert code == 0, err
    assert_schema_valid(out_path)
    report = json.loads(out_path.read_text())
    assert report["workspace"] == [0.0, 2.0, 1.0, 3.0] and report["scan_p"] is None


def test_error_outcomes_are_counted_apart(
    tmp_path: Path, records, capsys, assert_schema_valid
) -> None:
    path = tmp_path / "errors.jsonl"
    extra = [RolloutRecord(0.0, 0.0, failed=True, error="NaN state") for _ in range(2)]
    write_rollout_log(path, records + extra)
    out_path = tmp_path / "r.json"
    code, _, err = run_cli(
        capsys,
        "analyze",
        str(path),
        "--grid",
        "7",
        "--workspace=-0.3,0.3,-0.2,0.2",
        "--permutations",
        "0",
        "--select",
        "top:7",
        "--json",
        str(out_path),
    )
    assert code == 0, err
    assert_schema_valid(out_path)
    report = json.loads(out_path.read_text())
    assert report["n_rollouts"] == 980 and report["n_errors"] == 2
    assert sum(c["n"] for c in report["cells"]) == 980
    assert sum(c["n_errors"] for c in report["cells"]) == 2


def test_points_outside_the_workspace_warn(tmp_path: Path, log: Path, capsys) -> None:
    code, _, err = run_cli(
        capsys,
        "analyze",
        str(log),
        "--workspace=-0.1,0.1,-0.1,0.1",
        "--permutations",
        "0",
        "--select",
        "top:1",
        "--quiet",
    )
    assert code == 0 and "warning" in err and "outside the workspace" in err


GOOD = '{"x": 0.1, "y": 0.1, "failed": false}\n'


@pytest.mark.parametrize(
    ("content", "args", "expected"),
    [
        (None, [], "not found"),
        (GOOD + "{oops\n", [], ":2: malformed JSON"),
        (GOOD + '{"x": NaN, "y": 0, "failed": true}\n', [], ":2: malformed JSON"),
        (GOOD + '{"x": 0.1, "y": 0.1, "failed": "maybe"}\n', [], ":2: field 'failed'"),
        (GOOD + '{"x": 0.1, "y": 0.1}\n', [], ":2: missing field 'failed'"),
        ("", [], "holds no rollouts"),
        (GOOD, ["--workspace=0.3,-0.3,-0.2,0.2"], "--workspace"),
        (GOOD, ["--workspace=0,1,2"], "expected 4 numbers"),
        (GOOD, ["--workspace=-0.3,0.3,-0.2,0.2", "--grid", "0"], "--grid"),
        (GOOD, ["--workspace=-0.3,0.3,-0.2,0.2", "--grid", "seven"], "--grid"),
        (GOOD, ["--workspace=-0.3,0.3,-0.2,0.2", "--select", "best"], "--select"),
        (GOOD, ["--workspace=-0.3,0.3,-0.2,0.2", "--select", "top:0"], "--select"),
        (GOOD, ["--workspace=-0.3,0.3,-0.2,0.2", "--alpha", "1.5"], "--alpha"),
        (GOOD, ["--workspace=-0.3,0.3,-0.2,0.2", "--max-window", "0"], "--max-window"),
        (GOOD, ["--workspace=-0.3,0.3,-0.2,0.2", "--permutations", "-1"], "--permutations"),
        (GOOD, [], "bounding box is degenerate"),
        ('{"header": {"select": "best"}}\n' + GOOD, ["--workspace=0,1,0,1"], "header field"),
        ('{"header": {"grid": 0}}\n' + GOOD, [], ":1: header grid"),
    ],
)
def test_bad_input_exits_2_with_a_located_message(
    tmp_path: Path, capsys, content: str | None, args: list[str], expected: str
) -> None:
    path = tmp_path / "bad.jsonl"
    if content is not None:
        path.write_text(content)
    code, _, err = run_cli(capsys, "analyze", str(path), *args, "--json", str(tmp_path / "r.json"))
    assert code == 2
    assert "Traceback" not in err
    assert err.startswith("pytest-pbs analyze: error: ")
    assert expected in err
    if expected.startswith(":"):
        assert f"{path}{expected}" in err  # file:line
    elif content is None or "no rollouts" in expected:
        assert str(path) in err
    assert not (tmp_path / "r.json").exists()


def test_help_explains_negative_bounds(capsys) -> None:
    code, out, _ = run_cli(capsys, "analyze", "--help")
    assert code == 0 and "--workspace=-0.3,0.3,-0.2,0.2" in out


@pytest.mark.slow
def test_console_script_exit_codes(tmp_path: Path, log: Path, assert_schema_valid) -> None:
    script = Path(sys.executable).parent / "pytest-pbs"
    if not script.exists():
        pytest.skip("pytest-pbs console script not installed in this environment")
    out_path = tmp_path / "report.json"
    ok = subprocess.run(
        [
            str(script),
            "analyze",
            str(log),
            "--workspace=-0.3,0.3,-0.2,0.2",
            "--grid",
            "7",
            "--permutations",
            "99",
            "--json",
            str(out_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert ok.returncode == 0, ok.stderr
    assert_schema_valid(out_path)
    assert set(json.loads(out_path.read_text())) >= TOP_LEVEL
    bad_log = tmp_path / "bad.jsonl"
    bad_log.write_text(GOOD + '{"x": NaN, "y": 0, "failed": true}\n')
    bad = subprocess.run(
        [str(script), "analyze", str(bad_log), "--workspace=0,1,0,1"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert bad.returncode == 2, bad.stderr
    assert "Traceback" not in bad.stderr
    assert f"pytest-pbs analyze: error: {bad_log}:2: " in bad.stderr


def test_unwritable_json_path_exits_2(tmp_path: Path, log: Path, capsys) -> None:
    target = tmp_path / "a_directory"
    target.mkdir()
    code, _, err = run_cli(
        capsys, "analyze", str(log), "--permutations", "0", "--json", str(target)
    )
    assert code == 2 and "Traceback" not in err
    assert f"--json {target}: cannot write the report" in err
