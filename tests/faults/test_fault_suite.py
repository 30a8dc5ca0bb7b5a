"""Fault injection through real pytest subprocesses on a synthetic (numpy-only) pbs test.

Each scenario (see ``fault_helpers``) injects one fault into a run and compares what survived
with an uninterrupted run of the same command: no rollout may be lost, no finished rollout run
again, and every cell the fault did not touch must equal the uninterrupted run's.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import fault_helpers as fh
import fault_run_helpers as frh
import pytest


def _check(outcome: fh.FaultOutcome) -> None:
    assert outcome.survived, outcome
    assert outcome.lost == 0, outcome
    assert outcome.redone == 0, outcome


@pytest.mark.slow
def test_killed_at_40_percent_under_xdist_and_resumed_equals_uninterrupted(
    fault_work: Path,
) -> None:
    outcome = fh.kill_and_resume(fault_work, 0.4, "-n", "2")
    _check(outcome)


@pytest.mark.slow
def test_worker_abort_makes_that_cell_errors_and_leaves_the_others(fault_work: Path) -> None:
    _check(fh.worker_abort(fault_work))


@pytest.mark.slow
def test_hung_rollout_becomes_a_timeout_error(fault_work: Path) -> None:
    _check(fh.hung_rollout(fault_work))


@pytest.mark.slow
def test_dropped_policy_server_errors_name_its_address(fault_work: Path) -> None:
    _check(fh.remote_drop(fault_work))


@pytest.mark.slow
def test_torn_journal_line_is_dropped_and_run_again(fault_work: Path) -> None:
    _check(fh.torn_line(fault_work))


def test_unwritable_report_directory_is_a_usage_error_before_any_rollout(
    fault_work: Path,
) -> None:
    _check(fh.readonly_report_dir(fault_work))


@pytest.mark.slow
def test_full_disk_keeps_the_journal_intact_and_resume_finishes(fault_work: Path) -> None:
    _check(fh.full_disk(fault_work))


@pytest.mark.slow
def test_a_native_crash_mid_cell_keeps_the_rollouts_that_finished(fault_work: Path) -> None:
    _check(frh.crash_mid_cell(fault_work))


@pytest.mark.slow
def test_resume_continues_only_the_latest_run_and_its_policy(fault_work: Path) -> None:
    _check(frh.latest_run_resume(fault_work))


def _copy_of_baseline(fault_work: Path, name: str) -> Path:
    report = fault_work / name
    shutil.copytree(fh.baseline(fault_work), report)
    return report


@pytest.mark.slow
def test_resume_with_another_seed_is_a_usage_error_naming_the_journal(fault_work: Path) -> None:
    report = _copy_of_baseline(fault_work, "other-seed")
    result = fh.run(
        fault_work / "project", report, "-p", "no:xdist", "--pbs-resume", "--pbs-seed=7"
    )
    assert result.returncode == 4, result.output
    assert "journal" in result.output and ".journal" in result.output
    assert "seed = 0" in result.output and "seed = 7" in result.output


@pytest.mark.slow
def test_resume_in_another_scene_is_a_usage_error(fault_work: Path) -> None:
    report = _copy_of_baseline(fault_work, "other-scene")
    # drop one journaled rollout so the resumed cell records again, in another scene
    (path,) = report.glob("*.journal/*.jsonl")
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join(lines[:-1]))
    result = fh.run(
        fault_work / "project",
        report,
        "-p",
        "no:xdist",
        "--pbs-resume",
        env=fh.environment(PBS_SCENE="another_scene"),
    )
    assert result.returncode == 4, result.output
    assert "recorded in scene 'synthetic_field'" in result.output
    assert "another_scene" in result.output


@pytest.mark.slow
def test_a_garbled_journal_header_is_a_usage_error_naming_the_file(fault_work: Path) -> None:
    report = _copy_of_baseline(fault_work, "garbled-header")
    (path,) = report.glob("*.journal/*.jsonl")
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b'{"header": 5}\n' + b"".join(lines[1:]))
    result = fh.run(fault_work / "project", report, "-p", "no:xdist", "--pbs-resume")
    assert result.returncode == 4, result.output
    assert "does not start with a pytest-pbs journal header" in result.output
    assert path.name in result.output and "Traceback" not in result.output
