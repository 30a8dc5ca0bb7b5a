"""``--pbs-early-stop`` under the plugin: stages within one run, later stages skipped as not
needed once the verdict is settled, the same outcome with and without xdist."""

from __future__ import annotations

import fnmatch
import json

import pytest

# Test doubles: synthetic failure fields, one with a strong 2x2-cell blind spot, one that
# never fails (a clean policy).
TEST = """
import numpy as np
import pytest

def synthetic_failure_probability(x, y):
    return 0.9 if (0.3 <= x <= 0.55 and 0.3 <= y <= 0.55) else 0.05

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), k=20)
def test_spot(pbs_cell):
    for p in pbs_cell.positions:
        rng = np.random.default_rng(p.seed)
        pbs_cell.record(p, failed=bool(rng.random() < synthetic_failure_probability(p.x, p.y)))

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), k=20)
def test_clean(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=False)
"""

MODES = [["-p", "no:xdist"], ["-n", "0"], ["-n", "2"]]
MODE_IDS = ["no-xdist", "n0", "n2"]


def _report(out, name: str) -> dict:
    return json.loads((out / f"test_s__{name}.report.json").read_text())


def _comparable(report: dict) -> dict:
    return {k: v for k, v in report.items() if k not in ("reproduce", "timings")}


def test_both_outcomes_settle_early_in_every_mode(
    pytester: pytest.Pytester,
) -> None:
    pytester.makepyfile(test_s=TEST)
    reports = []
    for mode, args in zip(MODE_IDS, MODES, strict=True):
        out = pytester.path / mode
        result = pytester.runpytest_subprocess(*args, "--pbs-early-stop", f"--pbs-report={out}")
        assert result.ret == 1, mode
        spot, clean = _report(out, "test_spot"), _report(out, "test_clean")
        assert spot["early_stop"]["stopped_at"] == 1 and spot["early_stop"]["decision"] == "fail"
        # A policy that never fails gives the conditional acceptance nothing to go on (given no
        # failure, no window can look safer than another): it runs every stage, then passes.
        assert clean["early_stop"]["stopped_at"] == 10
        assert clean["early_stop"]["decision"] == "pass"
        assert not spot["verdict"]["passed"] and clean["verdict"]["passed"]
        assert spot["n_rollouts"] == 49 * 2 and clean["n_rollouts"] == 49 * 20
        assert spot["early_stop"]["budget"] == 980
        assert "early-stop scan's max LLR" in " ".join(spot["verdict"]["reasons"])
        # the spot ran stage 1 and the clean policy every stage; the rest was not needed
        result.assert_outcomes(passed=49 + 490, skipped=441)
        result.stdout.fnmatch_lines(
            [
                "*early stop: PASS decided at the last stage: stage 10 of 10, 980 of 980 rollouts*",
                "*early stop: FAIL settled: stage 1 of 10, 98 of 980 rollouts (10% of the budget)",
            ],
            consecutive=False,
        )
        reports.append((_comparable(spot), _comparable(clean)))
    assert reports[1] == reports[0] and reports[2] == reports[0]


def test_html_report_says_where_it_stopped(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_s=TEST)
    out = pytester.path / "rep"
    pytester.runpytest("-p", "no:xdist", "--pbs-early-stop=2", f"--pbs-report={out}")
    page = (out / "test_s__test_spot.html").read_text()
    assert "early stop: FAIL settled: stage 1 of 2, 490 of 980 rollouts" in page


def test_marker_and_ini_set_the_stages(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_s=TEST.replace("k=20)\ndef test_clean", "k=20, early_stop=4)\ndef test_clean")
    )
    pytester.makeini("[pytest]\npbs_early_stop = 2\n")
    result = pytester.runpytest("-p", "no:xdist", f"--pbs-report={pytester.path / 'rep'}")
    assert _report(pytester.path / "rep", "test_clean")["early_stop"]["stages"] == 4
    assert _report(pytester.path / "rep", "test_spot")["early_stop"]["stages"] == 2
    assert result.ret == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--pbs-early-stop=1"], "*invalid early_stop '1' from command-line option*"),
        (["--pbs-early-stop", "--pbs-control"], "*cannot be combined with --pbs-control*"),
        (["--pbs-early-stop", "--pbs-strategy=random"], "*has stages of its own*"),
        (["--pbs-early-stop", "--pbs-max-fr=0.5"], "*decides on the scan alone*"),
    ],
)
def test_refused_combinations_say_why(
    pytester: pytest.Pytester, args: list[str], message: str
) -> None:
    pytester.makepyfile(test_s=TEST)
    result = pytester.runpytest("-p", "no:xdist", *args)
    assert result.ret in (pytest.ExitCode.USAGE_ERROR, pytest.ExitCode.INTERRUPTED)
    text = result.stdout.lines + result.stderr.lines
    assert any(fnmatch.fnmatch(line, message) for line in text), "\n".join(text)


FACTOR_TEST = """
import pytest

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=4, factors={"light": [0.5, 1.0]})
def test_levels(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=False)

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=4, strategy="sequential")
def test_staged(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=False)
"""


def test_a_run_wide_early_stop_leaves_tests_with_their_own_stages_at_full_budget(
    pytester: pytest.Pytester,
) -> None:
    # --pbs-early-stop on the command line meets a factor test and a staged-strategy test: both
    # run as they would without it (one item per level and cell, resp. their own stage 1), each
    # with a warning, instead of failing the collection of every test in the run.
    pytester.makepyfile(test_f=FACTOR_TEST)
    report = pytester.path / "report"
    result = pytester.runpytest("-p", "no:xdist", "--pbs-early-stop", f"--pbs-report={report}")
    result.assert_outcomes(passed=2 * 4 + 4)
    result.stdout.fnmatch_lines(["*test_levels runs at its full budget*"])
    result.stdout.fnmatch_lines(["*test_staged runs at its full budget*"])


def test_early_stop_in_the_marker_of_a_factor_test_is_refused(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_f=FACTOR_TEST.replace(
            'factors={"light": [0.5, 1.0]})', 'factors={"light": [0.5, 1.0]}, early_stop=2)'
        )
    )
    result = pytester.runpytest("-p", "no:xdist")
    result.stdout.fnmatch_lines(["*early stop of*test_levels cannot be combined with factors=*"])


def test_early_stop_switched_off_in_the_ini_warns_no_test(pytester: pytest.Pytester) -> None:
    # ini pbs_early_stop = off is parsed by the option's own parser (0 stages): the factor and
    # staged-strategy tests are not told that early stop passed them by
    pytester.makeini("[pytest]\npbs_early_stop = off\n")
    pytester.makepyfile(test_f=FACTOR_TEST)
    result = pytester.runpytest("-p", "no:xdist", f"--pbs-report={pytester.path / 'report'}")
    result.assert_outcomes(passed=2 * 4 + 4)
    assert "full budget" not in result.stdout.str()
