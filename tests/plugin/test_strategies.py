"""Search strategies under the plugin: one stage per run, deterministic under xdist."""

from __future__ import annotations

import json

import pytest

# Test double: a synthetic failure field with a 2x2-cell hot spot.
TEST = """
import numpy as np
import pytest

def synthetic_failure_probability(x, y):
    return 0.65 if (0.3 <= x <= 0.55 and 0.3 <= y <= 0.55) else 0.15

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), k=10)
def test_policy(pbs_cell):
    for p in pbs_cell.positions:
        rng = np.random.default_rng(p.seed)
        failed = rng.random() < synthetic_failure_probability(p.x, p.y)
        pbs_cell.record(p, failed=bool(failed))
"""


def _log(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()[1:]]


@pytest.mark.parametrize("args", [["-p", "no:xdist"], ["-n", "2"]], ids=["no-xdist", "n2"])
def test_adaptive_runs_in_two_stages_and_spends_the_budget(
    pytester: pytest.Pytester, args: list[str]
) -> None:
    pytester.makepyfile(test_s=TEST)
    out = pytester.path / "rep"
    first = pytester.runpytest_subprocess(*args, "--pbs-strategy=adaptive", f"--pbs-report={out}")
    assert first.ret == 0
    first.stdout.fnmatch_lines(["*stage 1 of 2 of strategy 'adaptive' done*"])
    stage0 = _log(out / "test_s__test_policy.stage0.rollouts.jsonl")
    assert len(stage0) == 49 * 5
    second = pytester.runpytest_subprocess(*args, "--pbs-strategy=adaptive", f"--pbs-report={out}")
    assert second.ret == 1  # the hot spot is found
    rows = _log(out / "test_s__test_policy.rollouts.jsonl")
    assert len(rows) == 49 * 10
    assert not (out / "test_s__test_policy.stage0.rollouts.jsonl").exists()
    report = json.loads((out / "test_s__test_policy.report.json").read_text())
    assert report["n_rollouts"] == 490 and report["settings"]["strategy"] == "adaptive"


def test_stages_are_identical_with_and_without_xdist(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_s=TEST)
    logs = []
    for name, args in (("a", ["-p", "no:xdist"]), ("b", ["-n", "2"])):
        out = pytester.path / name
        for _ in range(2):
            pytester.runpytest_subprocess(*args, "--pbs-strategy=adaptive", f"--pbs-report={out}")
        logs.append(_log(out / "test_s__test_policy.rollouts.jsonl"))
    assert logs[0] == logs[1]


def test_random_strategy_is_one_stage(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_s=TEST)
    out = pytester.path / "rep"
    result = pytester.runpytest("-p", "no:xdist", "--pbs-strategy=random", f"--pbs-report={out}")
    assert result.ret == 1
    assert len(_log(out / "test_s__test_policy.rollouts.jsonl")) == 490


def test_multi_stage_strategy_needs_a_report_dir(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_s=TEST)
    result = pytester.runpytest("-p", "no:xdist", "--pbs-strategy=adaptive")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stdout.fnmatch_lines(["*runs in stages*--pbs-report=DIR*"])


def test_unknown_strategy_names_the_option(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_s=TEST)
    result = pytester.runpytest("-p", "no:xdist", "--pbs-strategy=bogus")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*unknown search strategy 'bogus' from command-line option*"])
