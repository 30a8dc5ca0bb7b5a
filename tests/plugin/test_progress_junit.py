"""The progress line and the JUnit XML properties, with and without xdist."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from pytest_pbs.report.progress import Progress

TEST = """
import pytest

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=3, k=4)
def test_policy(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=p.k == 0)
"""


@pytest.mark.parametrize("args", [["-p", "no:xdist"], ["-n", "2"]], ids=["no-xdist", "n2"])
def test_progress_line_and_junit(pytester: pytest.Pytester, args: list[str]) -> None:
    pytester.makepyfile(test_p=TEST)
    xml = pytester.path / "junit.xml"
    result = pytester.runpytest_subprocess(*args, f"--junitxml={xml}")
    result.stdout.fnmatch_lines(["pbs: 9/9 cells, 36 rollouts (*/s), 9 failures, 0 errors"])
    root = ET.parse(xml).getroot()
    cases = root.findall(".//testcase")
    assert len(cases) == 9
    props = {p.get("name"): p.get("value") for p in cases[0].findall(".//property")}
    assert props == {"pbs_n": "4", "pbs_failures": "1", "pbs_errors": "0"}
    suite = {p.get("name"): p.get("value") for p in root.findall("./testsuite/properties/property")}
    assert suite["pbs[test_p.py::test_policy].verdict"] == "PASS"
    assert suite["pbs[test_p.py::test_policy].r0c0"].startswith("n=4 failures=1 llr=")


def test_progress_is_quiet_under_q(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_p=TEST)
    result = pytester.runpytest("-p", "no:xdist", "-q")
    assert "pbs: 9/9 cells" not in result.stdout.str()


def test_progress_counts_and_throttles() -> None:
    progress = Progress(total_cells=3, interval=10.0, started=0.0, _last_line=0.0)
    progress.add([{"failed": True}, {"failed": False}, {"failed": False, "error": "boom"}])
    assert not progress.due(now=1.0)
    assert progress.due(now=11.0)
    assert progress.line(now=2.0) == "pbs: 1/3 cells, 2 rollouts (1.0/s), 1 failures, 1 errors"
    progress.add([])
    progress.add([])
    assert progress.due(now=12.0)  # the last cell always shows
