"""``pytest-pbs simulate``: good path, JSON contract, and bad input (exit 2, one line)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.cli import main


@pytest.fixture
def truth_file(tmp_path: Path) -> Path:
    """Test double: a synthetic 14 x 14 truth map with one 0.7 plateau on base 0.15."""
    truth = np.full((14, 14), 0.15)
    truth[8:12, 2:6] = 0.7
    path = tmp_path / "synthetic_truth.npy"
    np.save(path, truth)
    return path


@pytest.mark.parametrize("strategy", ["uniform", "random", "adaptive", "sequential"])
def test_simulate_writes_metrics(
    truth_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], strategy: str
) -> None:
    out = tmp_path / "out.json"
    code = main(
        [
            "simulate",
            "--truth",
            str(truth_file),
            "--workspace=-0.3,0.3,-0.2,0.2",
            "--grid",
            "7",
            "--budget",
            "490",
            "--strategy",
            strategy,
            "--select",
            "top:4",
            "--delta",
            "0.2",
            "--repeats",
            "5",
            "--seed",
            "1",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads(out.read_text())
    for metric in ("precision", "recall", "f1", "iou"):
        assert set(report[metric]) == {"mean", "std", "se"}
        assert 0.0 <= report[metric]["mean"] <= 1.0
    for key in (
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
    ):
        assert key in report
    assert report["grid"] == 7 and report["workspace"] == [-0.3, 0.3, -0.2, 0.2]
    assert report["n_rollouts"] == 490 and len(report["cells"]) == 49
    assert report["selection"] == "top:4"
    assert len(report["simulate"]["per_repeat"]["f1"]) == 5
    assert "f1" in capsys.readouterr().out


def test_simulate_is_reproducible(truth_file: Path, tmp_path: Path) -> None:
    args = [
        "simulate",
        "--truth",
        str(truth_file),
        "--budget",
        "245",
        "--repeats",
        "4",
        "--strategy",
        "sequential",
        "--quiet",
        "--json",
    ]
    assert main([*args, str(tmp_path / "a.json")]) == 0
    assert main([*args, str(tmp_path / "b.json")]) == 0
    assert (tmp_path / "a.json").read_text() == (tmp_path / "b.json").read_text()


def _bad(tmp_path: Path, name: str, values: object) -> Path:
    path = tmp_path / name
    np.save(path, np.asarray(values))
    return path


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--strategy", "bogus"], "expected one of uniform, random, adaptive, sequential"),
        (["--budget", "48"], "at least N^2 = 49"),
        (["--budget", "abc"], "invalid budget 'abc'"),
        (["--strategy", "adaptive", "--budget", "100"], "at least 5 x N^2 = 245"),
        (["--select", "top:0"], "invalid selection"),
        (["--delta", "0.95"], "reference region"),
        (["--delta", "nan"], "must be finite"),
        (["--repeats", "0"], "invalid repeats"),
        (["--grid", "0"], "invalid grid"),
        (["--workspace=1,0,0,1"], "empty or inverted"),
    ],
)
def test_bad_options(
    truth_file: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    code = main(["simulate", "--truth", str(truth_file), "--repeats", "2", *extra])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err
    assert "Traceback" not in err
    assert err.startswith("pytest-pbs simulate: error:") and err.count("\n") == 1


@pytest.mark.parametrize(
    ("name", "values", "message"),
    [
        ("missing.npy", None, "truth map not found"),
        ("flat.npy", np.zeros(7), "2-D"),
        ("nan.npy", np.array([[0.1, np.nan], [0.2, 0.3]]), "NaN"),
        ("range.npy", np.array([[0.1, 1.2], [0.2, 0.3]]), "[0, 1]"),
        ("text.npy", np.array([["a"]]), "numeric"),
        ("garbage.npy", "garbage", "not a readable .npy"),
    ],
)
def test_bad_truth(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, values: object, message: str
) -> None:
    path = tmp_path / name
    if isinstance(values, np.ndarray):
        np.save(path, values)
    elif values == "garbage":
        path.write_bytes(b"\x00garbage")
    code = main(["simulate", "--truth", str(path), "--repeats", "2"])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and "Traceback" not in err


def test_significant_uses_the_commands_scan_settings_and_reports_scan_p(
    truth_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out.json"
    code = main(
        [
            "simulate",
            "--truth",
            str(truth_file),
            "--grid",
            "7",
            "--budget",
            "490",
            "--select",
            "significant",
            "--max-window",
            "2",
            "--permutations",
            "99",
            "--alpha",
            "0.1",
            "--repeats",
            "2",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads(out.read_text())
    assert report["max_window"] == 2
    assert report["scan_p"] is not None and 0 < report["scan_p"] <= 1
    assert "SE of the mean" in capsys.readouterr().out


def test_several_strategies_share_common_random_numbers(
    truth_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out.json"
    code = main(
        [
            "simulate",
            "--truth",
            str(truth_file),
            "--grid",
            "7",
            "--budget",
            "490",
            "--strategy",
            "uniform,random",
            "--repeats",
            "3",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads(out.read_text())
    assert [s["strategy"] for s in report["strategies"]] == ["uniform", "random"]
    assert set(report["paired_differences"]["random"]["f1"]) == {"mean", "se"}
    assert "f1 random - uniform" in capsys.readouterr().out


@pytest.mark.parametrize("permutations", ["1", "10"])
def test_permutations_that_cannot_reach_alpha_are_a_usage_error(
    truth_file: Path, capsys: pytest.CaptureFixture[str], permutations: str
) -> None:
    code = main(
        ["simulate", "--truth", str(truth_file), "--repeats", "1", "--permutations", permutations]
    )
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert f"R = {permutations}" in err and "alpha = 0.05" in err


def test_json_onto_an_unwritable_path_is_one_line(
    truth_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for target in (tmp_path, blocker / "out.json"):
        code = main(
            ["simulate", "--truth", str(truth_file), "--repeats", "1", "--json", str(target)]
        )
        err = capsys.readouterr().err
        assert code == 2, target
        assert err.startswith("pytest-pbs simulate: error: --json") and err.count("\n") == 1
        assert "Traceback" not in err
