"""A passing run that could not show a blind spot says so: INCONCLUSIVE / PASS (underpowered)."""

from __future__ import annotations

import json

import pytest

pytest_plugins = ["pytester"]

ALWAYS_FAILS = """
import pytest

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=3, k={k})
def test_policy(pbs_cell):
    for position in pbs_cell.positions:
        pbs_cell.record(position, failed={failed})
"""


@pytest.mark.parametrize("mode", [["-p", "no:xdist"], ["-n", "0"], ["-n", "2"]])
def test_a_policy_failing_everywhere_is_inconclusive(pytester: pytest.Pytester, mode) -> None:
    if mode[:1] == ["-n"]:
        pytest.importorskip("xdist")
    pytester.makepyfile(test_stand_in=ALWAYS_FAILS.format(k=6, failed=True))
    result = pytester.runpytest(*mode, "--pbs-report=out", "--pbs-permutations=99")
    result.stdout.fnmatch_lines(["*verdict: INCONCLUSIVE (the policy failed in 100.0%*"])
    report = json.loads(next((pytester.path / "out").glob("*.report.json")).read_text())
    assert report["verdict"]["passed"] is True
    assert report["verdict"]["label"].startswith("INCONCLUSIVE (the policy failed in 100.0%")
    assert report["power"]["status"] == "inconclusive"


def test_a_small_budget_passes_as_underpowered(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_small="""
import pytest

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=3, k=2)
def test_policy(pbs_cell):
    for position in pbs_cell.positions:
        pbs_cell.record(position, failed=position.k == 0)
"""
    )
    result = pytester.runpytest("-p", "no:xdist", "--pbs-report=out", "--pbs-permutations=99")
    result.stdout.fnmatch_lines(
        ["*verdict: PASS (underpowered: no 2x2 blind spot above FR 0.50, however strong, is seen*"]
    )
    result.stdout.fnmatch_lines(["*power: at FR 0.50 and 2 rollouts per cell, the smallest rise*"])
