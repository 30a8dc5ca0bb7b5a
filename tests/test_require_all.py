"""The strict switch of ``make test``: under ``PBS_REQUIRE_ALL=1`` a skip is a failure."""

from __future__ import annotations

from pathlib import Path

import pytest

CONFTEST = Path(__file__).with_name("conftest.py")

SKIPPING = """
import pytest

def test_runs():
    pass

def test_skips_at_run_time():
    pytest.skip("no browser here")

@pytest.mark.skipif(True, reason="no checkpoint here")
def test_skipif_marker():
    pass

def test_importorskip():
    pytest.importorskip("a_module_that_does_not_exist_pbs")

@pytest.mark.xfail(reason="known")
def test_expected_failure():
    assert False
"""


@pytest.fixture
def suite(pytester: pytest.Pytester) -> pytest.Pytester:
    pytester.makeconftest(CONFTEST.read_text())
    pytester.makepyfile(test_skipping=SKIPPING)
    pytester.makepyfile(
        test_module_skip='import pytest\npytest.importorskip("a_module_that_does_not_exist_pbs")\n'
    )
    return pytester


def test_without_the_switch_skips_stay_skips(
    suite: pytest.Pytester, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("PBS_REQUIRE_ALL", raising=False)
    result = suite.runpytest("-p", "no:xdist")
    result.assert_outcomes(passed=1, skipped=4, xfailed=1)


# The reports are made where the tests run: on the workers under -n 2.
@pytest.mark.parametrize("xdist", [["-p", "no:xdist"], ["-n", "0"], ["-n", "2"]])
def test_the_switch_turns_every_skip_into_a_failure(
    suite: pytest.Pytester, monkeypatch: pytest.MonkeyPatch, xdist: list[str]
) -> None:
    monkeypatch.setenv("PBS_REQUIRE_ALL", "1")
    result = suite.runpytest("--continue-on-collection-errors", *xdist)
    # A skip at import is a collection error, a skipif marker one at setup (an error too).
    result.assert_outcomes(passed=1, failed=2, errors=2, xfailed=1)
    result.stdout.fnmatch_lines(["*skipped under PBS_REQUIRE_ALL=1*no browser here*"])
    result.stdout.fnmatch_lines(["*skipped under PBS_REQUIRE_ALL=1*no checkpoint here*"])
    assert result.ret == 1


def test_zero_means_off(suite: pytest.Pytester, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PBS_REQUIRE_ALL", "0")
    suite.runpytest("-p", "no:xdist").assert_outcomes(passed=1, skipped=4, xfailed=1)
