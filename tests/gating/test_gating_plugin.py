"""Baselines, the run store, --pbs-compare and the control arm, through pytester."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pytest_pbs.cli import main as cli_main

# Test double: a synthetic failure field; HOT toggles a 2x2-cell blind spot (x, y in [0.3, 0.55]).
POLICY_TEST = """
import os
import numpy as np
import pytest

HOT = os.path.exists("HOT")

def synthetic_failure_probability(x, y, distractor_present=True):
    if HOT and distractor_present and 0.3 <= x <= 0.55 and 0.3 <= y <= 0.55:
        return 0.65
    return 0.15

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), k=16)
def test_policy(pbs_cell):
    for p in pbs_cell.positions:
        rng = np.random.default_rng(p.seed)
        q = synthetic_failure_probability(p.x, p.y, pbs_cell.distractor_present)
        pbs_cell.record(p, failed=bool(rng.random() < q))
"""


@pytest.fixture
def project(pytester: pytest.Pytester) -> pytest.Pytester:
    pytester.makepyfile(test_policy=POLICY_TEST)
    return pytester


def _run(pytester: pytest.Pytester, hot: bool, *args: str) -> pytest.RunResult:
    flag = pytester.path / "HOT"
    if hot:
        flag.touch()
    else:
        flag.unlink(missing_ok=True)
    return pytester.runpytest("-p", "no:xdist", "--pbs-permutations=299", *args)


def test_new_blind_spot_against_a_flat_baseline_fails_naming_it(project: pytest.Pytester) -> None:
    flat = _run(project, False, "--pbs-seed=1", "--pbs-report=flat")
    assert flat.ret == 0
    hot = _run(project, True, "--pbs-seed=2", "--pbs-baseline=flat")
    assert hot.ret == 1
    hot.stdout.fnmatch_lines(["*compared with flat*", "*new blind spot: cells r*c* x [[]*"])


def test_same_policy_against_its_own_earlier_report_passes(project: pytest.Pytester) -> None:
    assert _run(project, True, "--pbs-seed=3", "--pbs-report=before").ret == 1
    baseline = project.path / "before" / "test_policy__test_policy.report.json"
    again = _run(project, True, "--pbs-seed=4", f"--pbs-baseline={baseline}")
    assert again.ret == 0, again.stdout.str()
    again.stdout.fnmatch_lines(["*known blind spot, no significant change: cells*"])


@pytest.mark.parametrize("content", [None, "{not json", '{"grid": 7}'])
def test_missing_or_corrupt_baseline_is_a_usage_error(
    project: pytest.Pytester, content: str | None, schema_exempt
) -> None:
    path = schema_exempt(project.path / "base.report.json")
    if content is not None:
        path.write_text(content)
    result = _run(project, True, f"--pbs-baseline={path}")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines([f"*{path}*"])


def test_baseline_from_another_grid_is_a_usage_error(project: pytest.Pytester) -> None:
    assert _run(project, False, "--pbs-grid=5", "--pbs-report=small").ret == 0
    result = _run(project, False, "--pbs-baseline=small")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stdout.fnmatch_lines(["*baseline small*5x5 grid*7x7*"])


def test_store_save_compare_and_list(
    project: pytest.Pytester, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _run(project, False, "--pbs-seed=5", "--pbs-save=flat").ret == 0
    same = _run(project, False, "--pbs-seed=6", "--pbs-compare", "--pbs-compare-fail=fr:+0.1")
    assert same.ret == 0, same.stdout.str()
    hot = _run(project, True, "--pbs-seed=7", "--pbs-compare=flat", "--pbs-autosave")
    assert hot.ret == 1
    hot.stdout.fnmatch_lines(["*new blind spot*", "*saved this run as *0002_*"])
    store = project.path / ".pbs"
    assert cli_main(["list", "--store", str(store)]) == 0
    listing = capsys.readouterr().out
    assert "0001_" in listing and "0002_" in listing
    assert cli_main(["compare", "1", "2", "--store", str(store)]) == 1
    assert "REGRESSION" in capsys.readouterr().out
    missing = _run(project, False, "--pbs-compare=0099")
    assert missing.ret == pytest.ExitCode.USAGE_ERROR


def test_compare_cli_on_report_files(
    project: pytest.Pytester, capsys: pytest.CaptureFixture[str]
) -> None:
    _run(project, False, "--pbs-seed=8", "--pbs-report=a")
    _run(project, False, "--pbs-seed=9", "--pbs-report=b")
    _run(project, True, "--pbs-seed=10", "--pbs-report=c")
    assert cli_main(["compare", str(project.path / "a"), str(project.path / "b")]) == 0
    assert "no regression" in capsys.readouterr().out
    assert cli_main(["compare", str(project.path / "a"), str(project.path / "c")]) == 1
    assert cli_main(["compare", str(project.path / "a"), str(project.path / "nope")]) == 2


def test_control_arm_runs_the_same_seeds_without_the_distractor(project: pytest.Pytester) -> None:
    result = _run(project, True, "--pbs-control", "--pbs-grid=3", "--pbs-report=rep")
    result.assert_outcomes(passed=18)
    result.stdout.fnmatch_lines(["*control arm (distractor removed, same seeds): FR*"])
    report = json.loads(
        Path(project.path / "rep" / "test_policy__test_policy.report.json").read_text()
    )
    assert report["control"]["n_rollouts"] == report["n_rollouts"] == 9 * 16


def _report_of(project: pytest.Pytester, folder: str) -> dict:
    path = project.path / folder / "test_policy__test_policy.report.json"
    return json.loads(path.read_text())


def _run_mode(pytester: pytest.Pytester, hot: bool, mode: str, *args: str) -> pytest.RunResult:
    flag = pytester.path / "HOT"
    if hot:
        flag.touch()
    else:
        flag.unlink(missing_ok=True)
    if mode == "n2":
        return pytester.runpytest_subprocess("-n", "2", "--pbs-permutations=299", *args)
    return pytester.runpytest("-p", "no:xdist", "--pbs-permutations=299", *args)


@pytest.mark.parametrize("mode", ["no-xdist", "n2"])
def test_early_stop_against_a_baseline_decides_early_both_ways(
    project: pytest.Pytester, mode: str
) -> None:
    assert _run(project, False, "--pbs-seed=11", "--pbs-report=base").ret == 0
    early = ("--pbs-seed=11", "--pbs-baseline=base", "--pbs-early-stop")
    same = _run_mode(project, False, mode, *early, "--pbs-report=s")
    assert same.ret == 0, same.stdout.str()
    section = _report_of(project, "s")["early_stop"]
    assert section["decision"] == "pass" and section["against"].startswith("base")
    assert section["n_rollouts"] <= section["budget"] / 2
    hot = _run_mode(project, True, mode, *early, "--pbs-report=h")
    assert hot.ret == 1
    section = _report_of(project, "h")["early_stop"]
    assert section["decision"] == "fail" and section["stopped_at"] < section["stages"]
    hot.stdout.fnmatch_lines(["*failure rose against the baseline base*strongest rise in cells*"])


def test_early_stop_needs_a_paired_single_baseline(project: pytest.Pytester) -> None:
    for folder, seed in (("a", 12), ("b", 13)):
        assert _run(project, False, f"--pbs-seed={seed}", f"--pbs-report={folder}").ret == 0
    other_seed = _run(project, False, "--pbs-seed=14", "--pbs-baseline=a", "--pbs-early-stop")
    assert other_seed.ret == pytest.ExitCode.USAGE_ERROR
    other_seed.stdout.fnmatch_lines(["*pairs each rollout*--pbs-seed=12*"])
    family = _run(
        project, False, "--pbs-seed=12", "--pbs-baseline=a", "--pbs-baseline=b", "--pbs-early-stop"
    )
    assert family.ret == pytest.ExitCode.USAGE_ERROR
    family.stdout.fnmatch_lines(["*family gate is a fixed-sample test*"])


def test_several_baselines_are_a_family(project: pytest.Pytester) -> None:
    for folder, seed in (("a", 21), ("b", 22), ("c", 23)):
        assert _run(project, False, f"--pbs-seed={seed}", f"--pbs-report={folder}").ret == 0
    family = ["--pbs-baseline=a", "--pbs-baseline=b", "--pbs-baseline=c"]
    same = _run(project, False, "--pbs-seed=24", *family, "--pbs-report=now")
    assert same.ret == 0, same.stdout.str()
    assert _report_of(project, "now")["baseline"]["family"] is True
    same.stdout.fnmatch_lines(["*note: within retrain variation of a family of 3 checkpoints*"])
    hot = _run(project, True, "--pbs-seed=25", *family)
    assert hot.ret == 1
    hot.stdout.fnmatch_lines(["*beyond retrain variation*"])
