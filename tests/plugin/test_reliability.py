"""The plugin's reliability fixes: colliding report stems, ids that look like stages, shuffled
early-stop items, clear errors instead of tracebacks, and messages said once.

Through pytester with xdist absent, ``-n 0`` and ``-n 2``. Every pbs test here is a test double:
a synthetic failure field drawn from each rollout's seed (``synthetic_*``), no simulator.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

MODES = {"no-xdist": ["-p", "no:xdist"], "n0": ["-n", "0"], "n2": ["-n", "2"]}


@pytest.fixture(params=list(MODES), ids=list(MODES))
def mode(request: pytest.FixtureRequest) -> list[str]:
    return MODES[request.param]


def _output(result: pytest.RunResult) -> list[str]:
    return [*result.stdout.lines, *result.stderr.lines]


def _said(result: pytest.RunResult, text: str) -> int:
    """How often ``text`` is said, outside pytest's one-line short test summary."""
    summary = ("ERROR ", "FAILED ")
    return sum(text in line and not line.startswith(summary) for line in _output(result))


RECORDING = """
import numpy as np
import pytest

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=3)
def test_policy(pbs_cell{extra_args}):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=bool(np.random.default_rng(p.seed).random() < 0.2))
"""


# ---------------------------------------------------------------- colliding report stems
def test_ids_that_differ_only_in_unsafe_characters_are_refused_at_collection(
    pytester: pytest.Pytester, mode: list[str]
) -> None:
    # "x y" and "x_y" have one report stem (test_s__test_policy_x_y): one journal, one stage
    # plan and one set of report files for two tests
    pytester.makepyfile(
        test_s=RECORDING.replace(
            "@pytest.mark.pbs", '@pytest.mark.parametrize("v", ["x y", "x_y"])\n@pytest.mark.pbs'
        ).format(extra_args=", v")
    )
    result = pytester.runpytest_subprocess(*mode, f"--pbs-report={pytester.path / 'rep'}")
    assert result.ret == pytest.ExitCode.USAGE_ERROR, "\n".join(_output(result))
    assert _said(result, "would share the report files") == 1
    result.stdout.fnmatch_lines(["*test_policy[[]x y[]] and *test_policy[[]x_y[]]*"])
    # refused before any rollout: nothing was written
    assert list((pytester.path / "rep").glob("*")) == []


def test_modules_of_one_name_in_two_folders_are_refused_at_collection(
    pytester: pytest.Pytester, mode: list[str]
) -> None:
    for folder in ("a", "b"):
        pytester.mkpydir(folder)
        (pytester.path / folder / "test_m.py").write_text(RECORDING.format(extra_args=""))
    result = pytester.runpytest_subprocess(*mode)
    assert result.ret == pytest.ExitCode.USAGE_ERROR, "\n".join(_output(result))
    assert _said(result, "would share the report files") == 1
    result.stdout.fnmatch_lines(["*a/test_m.py::test_policy and b/test_m.py::test_policy*"])


# ---------------------------------------------------------------- ids that look like stages
CRASHING = """
import os

import numpy as np
import pytest

@pytest.mark.parametrize("variant", ["s2"])
@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=4)
def test_policy(pbs_cell, variant):
    for p in pbs_cell.positions:
        if (pbs_cell.row, pbs_cell.col) == (1, 1) and p.k == 2:
            os.abort()  # a native crash of the worker, after two journaled rollouts
        pbs_cell.record(p, failed=bool(np.random.default_rng(p.seed).random() < 0.2))
"""


def test_a_user_id_like_a_stage_is_not_read_as_one(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_v=RECORDING.replace(
            "@pytest.mark.pbs", '@pytest.mark.parametrize("v", ["s2", "s3"])\n@pytest.mark.pbs'
        ).format(extra_args=", v")
    )
    out = pytester.path / "rep"
    result = pytester.runpytest_subprocess("-n", "2", f"--pbs-report={out}")
    result.assert_outcomes(passed=8)
    tests = sorted(json.loads(p.read_text())["test"] for p in out.glob("*.report.json"))
    assert tests == ["test_v.py::test_policy[s2]", "test_v.py::test_policy[s3]"]
    early = pytester.runpytest_subprocess("--collect-only", "-q", "--pbs-early-stop=2")
    early.stdout.fnmatch_lines(["test_v.py::test_policy[[]s2-s1_r0c0[]]", "*[[]s3-s2_r1c1[]]"])


def test_a_crash_in_a_cell_whose_id_looks_like_a_stage_keeps_its_journaled_rollouts(
    pytester: pytest.Pytester,
) -> None:
    pytester.makepyfile(test_crash=CRASHING)
    out = pytester.path / "rep"
    result = pytester.runpytest_subprocess("-n", "2", f"--pbs-report={out}")
    text = "\n".join(_output(result))
    assert "reported missing" not in text, text
    assert "its unfinished rollouts are errors" in text, text
    (path,) = out.glob("*.report.json")
    report = json.loads(path.read_text())
    assert report["test"] == "test_crash.py::test_policy[s2]"
    assert report["missing_cells"] == []
    crashed = next(c for c in report["cells"] if (c["row"], c["col"]) == (1, 1))
    # the two rollouts journaled before the crash are kept, the other two are errors
    assert (crashed["n"], crashed["n_errors"]) == (2, 2)


# ---------------------------------------------------------------- shuffled early-stop items
EARLY = """
import numpy as np
import pytest

def synthetic_failure_probability(x, y):
    return 0.9 if (x < 0.4 and y < 0.4) else 0.05

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=4, k=8, early_stop=4)
def test_spot(pbs_cell):
    for p in pbs_cell.positions:
        rng = np.random.default_rng(p.seed)
        pbs_cell.record(p, failed=bool(rng.random() < synthetic_failure_probability(p.x, p.y)))

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=4, k=8, early_stop=4)
def test_clean(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=False)
"""

# Test double of pytest-randomly: every process shuffles the items with one seed.
SHUFFLING_CONFTEST = """
import random

def pytest_collection_modifyitems(items):
    random.Random(1234).shuffle(items)
"""


def _early_reports(out: Path) -> dict[str, dict]:
    found = {}
    for path in out.glob("*.report.json"):
        report = json.loads(path.read_text())
        found[report["test"]] = {
            k: v for k, v in report.items() if k not in ("reproduce", "timings")
        }
    return found


def test_early_stop_under_xdist_with_shuffled_items_neither_hangs_nor_changes(
    pytester: pytest.Pytester,
) -> None:
    # shuffled, stage-2 items came first: each waited (900 s) for a decision on stage 1,
    # whose items were queued behind it on the same worker
    pytester.makepyfile(test_e=EARLY)
    ordered = pytester.path / "ordered"
    pytester.runpytest_subprocess("-n", "2", f"--pbs-report={ordered}", timeout=600)
    pytester.makeconftest(SHUFFLING_CONFTEST)
    for args in (["-n", "2"], ["-p", "no:xdist"]):
        shuffled = pytester.path / f"shuffled{len(args)}{args[-1]}"
        result = pytester.runpytest_subprocess(*args, f"--pbs-report={shuffled}", timeout=300)
        assert result.ret == 1, "\n".join(_output(result))
        assert _early_reports(shuffled) == _early_reports(ordered)
        sections = [r["early_stop"] for r in _early_reports(shuffled).values()]
        # the blind spot settled before the last stage (its later items were skipped), and
        # no test ran a rollout after its deciding stage
        assert _early_reports(shuffled)["test_e.py::test_spot"]["early_stop"]["stopped_at"] < 4
        assert [section["ignored_rollouts"] for section in sections] == [0, 0]


# ---------------------------------------------------------------- clear errors, said once
def test_an_adaptive_budget_too_small_for_the_grid_is_refused_at_collection(
    pytester: pytest.Pytester, mode: list[str]
) -> None:
    pytester.makepyfile(
        test_a=RECORDING.replace("k=3)", 'k=3, strategy="adaptive")').format(extra_args="")
    )
    result = pytester.runpytest_subprocess(*mode, f"--pbs-report={pytester.path / 'rep'}")
    assert result.ret == pytest.ExitCode.USAGE_ERROR, "\n".join(_output(result))
    assert _said(result, "strategy 'adaptive' needs a budget of at least 5 x N^2 = 20") == 1
    result.stdout.fnmatch_lines(["*grid^2 x K = 2^2 x 3*raise K or choose another strategy*"])
    assert "Traceback" not in "\n".join(_output(result))


LONG_LEVEL = """
import numpy as np
import pytest

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=3,
                 factors={"instruction": ["x" * 250, "short"]})
def test_policy(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=bool(np.random.default_rng(p.seed).random() < 0.2))
"""


@pytest.mark.parametrize("report", [False, True], ids=["no-report", "report"])
def test_a_250_character_factor_level_gets_files_of_valid_names(
    pytester: pytest.Pytester, mode: list[str], report: bool
) -> None:
    # its item id made a file stem over the 255 bytes a file name may have: the journal under
    # xdist (even without --pbs-report) and every report file raised OSError
    pytester.makepyfile(test_long=LONG_LEVEL)
    out = pytester.path / "rep"
    result = pytester.runpytest_subprocess(*mode, *([f"--pbs-report={out}"] if report else []))
    text = "\n".join(_output(result))
    assert result.ret == pytest.ExitCode.OK, text
    assert "File name too long" not in text
    result.assert_outcomes(passed=8)
    if report:
        files = sorted(p.name for p in out.iterdir())
        assert len([f for f in files if f.endswith(".report.json")]) == 2
        assert max(len(f.encode()) for f in files) <= 200, files


BUILT = """
import numpy as np
import pytest

class SyntheticPolicy:
    def reset(self):
        pass

    def select_action(self, observation):
        return np.zeros(1)

class SyntheticScene:
    horizon = 3

    def reset(self, xy, seed):
        return {"observation.state": np.zeros(1)}

    def step(self, action):
        return {"observation.state": np.zeros(1)}, True

    def success(self):
        return True

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=2)
def test_policy(pbs_cell):
    pbs_cell.run(scene=SyntheticScene, policy=SyntheticPolicy())
"""


def test_a_built_policy_given_to_run_is_explained_once(
    pytester: pytest.Pytester, mode: list[str]
) -> None:
    pytester.makepyfile(test_built=BUILT)
    result = pytester.runpytest_subprocess(*mode)
    assert result.ret == pytest.ExitCode.USAGE_ERROR, "\n".join(_output(result))
    # what to give instead, said once for the four cells
    assert _said(result, "policy= got a built policy (a SyntheticPolicy object)") == 1
    result.stdout.fnmatch_lines(
        ["*policy=SyntheticPolicy*functools.partial*pbs_cell.record(position, failed=...)*"]
    )
    assert _said(result, "usage error, said once under 'positional blind spots'") == 4
    # the verdict's advice fits a test that uses run()
    result.stdout.fnmatch_lines(["*no rollout was recorded: run them with pbs_cell.run(*"])


def test_a_usage_error_of_collection_is_printed_once(
    pytester: pytest.Pytester, mode: list[str]
) -> None:
    pytester.makepyfile(
        test_bad=RECORDING.replace("grid=2, k=3)", "grid=0, k=3)").format(extra_args="")
    )
    result = pytester.runpytest_subprocess(*mode)
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert _said(result, "invalid grid 0 from marker argument grid=") == 1


HOT = """
import numpy as np
import pytest

def synthetic_failure_probability(x, y):
    return 0.95 if (x < 0.5 and y < 0.5) else {base}

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=4, k=10)
def test_policy(pbs_cell):
    for p in pbs_cell.positions:
        rng = np.random.default_rng(p.seed)
        pbs_cell.record(p, failed=bool(rng.random() < synthetic_failure_probability(p.x, p.y)))
"""


def test_the_last_line_is_the_gate_verdict(pytester: pytest.Pytester, mode: list[str]) -> None:
    # every item passes: pytest's own last line was a green "16 passed" for a failed gate
    pytester.makepyfile(test_hot=HOT.format(base="0.02"))
    result = pytester.runpytest_subprocess(*mode, "--pbs-permutations=199")
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    lines = [line for line in result.stdout.lines if line.strip()]
    assert "16 passed" in lines[-2]
    assert "pytest-pbs: 1 of 1 pbs test(s) FAILED the gate (exit code 1)" in lines[-1]
    pytester.makepyfile(test_hot=HOT.format(base="0.95"))
    result = pytester.runpytest_subprocess(*mode, "--pbs-permutations=199")
    lines = [line for line in result.stdout.lines if line.strip()]
    assert "pytest-pbs: 1 pbs test(s) passed the gate" in lines[-1]


def test_the_help_names_the_baseline_file(pytester: pytest.Pytester) -> None:
    result = pytester.runpytest_subprocess("--help")
    text = " ".join(" ".join(result.stdout.lines).split())
    assert "<stem>.report.json is the baseline file --pbs-baseline reads" in text
    assert "gate against an earlier run's <stem>.report.json" in text


def test_early_stop_with_deselected_cells_decides_without_waiting(
    pytester: pytest.Pytester,
) -> None:
    # -k keeps two cells of each stage: stage 1 could never be complete, and every stage-2
    # item under xdist waited 900 s for its decision
    pytester.makepyfile(test_e=EARLY)
    reports = []
    for args in (["-n", "2"], ["-p", "no:xdist"]):
        out = pytester.path / f"rep{len(reports)}"
        result = pytester.runpytest_subprocess(
            *args, "-k", "test_clean and (r0c0 or r1c1)", f"--pbs-report={out}", timeout=300
        )
        # the 14 cells left out fail the verdict as not reported, as any missing cell does
        assert result.ret == 1, "\n".join(_output(result))
        report = _early_reports(out)["test_e.py::test_clean"]
        assert report["early_stop"]["looks"], "no stage was decided"
        assert len(report["missing_cells"]) == 14
        reports.append(report)
    assert reports[0] == reports[1]
