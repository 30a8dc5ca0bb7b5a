"""Plugin behaviour through pytester, with xdist absent, ``-n 0`` and ``-n 2``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pytest_pbs.cli import main as cli_main

# The test double: a synthetic failure-probability field with a 2x2-cell hot spot at
# +0.45 over a 0.15 base, drawn per rollout from the rollout's own seed.
HOT_SPOT_TEST = """
import numpy as np
import pytest

def synthetic_failure_probability(x, y):
    return 0.6 if (0.3 <= x <= 0.55 and 0.3 <= y <= 0.55) else 0.15

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0){marker_extra})
def test_policy(pbs_cell):
    for position in pbs_cell.positions:
        rng = np.random.default_rng(position.seed)
        failed = rng.random() < synthetic_failure_probability(position.x, position.y)
        pbs_cell.record(position, failed=bool(failed))
"""

FLAT_TEST = """
import numpy as np
import pytest

@pytest.mark.pbs(workspace=(-0.3, 0.3, -0.2, 0.2), k=10)
def test_policy(pbs_cell):
    for position in pbs_cell.positions:
        rng = np.random.default_rng(position.seed)
        pbs_cell.record(position, failed=bool(rng.random() < 0.2))
"""

MODES = {
    "no-xdist": ["-p", "no:xdist"],
    "n0": ["-n", "0"],
    "n2": ["-n", "2"],
}


@pytest.fixture(params=list(MODES), ids=list(MODES))
def plugin_args(request: pytest.FixtureRequest) -> list[str]:
    return MODES[request.param]


def _report(directory: Path) -> dict:
    (path,) = directory.glob("*.report.json")
    report = json.loads(path.read_text())
    # the command line and the wall-clock timings are not part of the reproducible content
    report.pop("reproduce")
    report.pop("timings", None)
    return report


def test_hot_spot_fails_the_session_identically_in_every_mode(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_hot=HOT_SPOT_TEST.format(marker_extra=""))
    reports = {}
    for mode, args in MODES.items():
        out = pytester.path / f"rep-{mode}"
        result = pytester.runpytest_subprocess(*args, "--pbs-seed=3", f"--pbs-report={out}")
        assert result.ret == 1, result.stdout.str()
        result.stdout.fnmatch_lines(["*positional blind spots*", "*verdict: FAIL*"])
        # the items themselves pass; the gate fails the session
        result.assert_outcomes(passed=49)
        reports[mode] = _report(out)
    assert reports["no-xdist"] == reports["n0"] == reports["n2"]
    report = reports["n2"]
    assert report["n_rollouts"] == 49 * 20
    assert report["scan_p"] <= 0.05
    assert report["regions"], "a significant hot spot must yield a region"
    hot = {(2, 2), (2, 3), (3, 2), (3, 3)}
    region_cells = {tuple(c) for region in report["regions"] for c in region["cells"]}
    assert hot & region_cells, f"regions {region_cells} miss the hot spot {hot}"


def test_nothing_lost_or_doubled_under_xdist(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_hot=HOT_SPOT_TEST.format(marker_extra=", k=7, grid=5"))
    out = pytester.path / "rep"
    result = pytester.runpytest_subprocess("-n", "2", f"--pbs-report={out}")
    result.assert_outcomes(passed=25)
    lines = (out / "test_hot__test_policy.rollouts.jsonl").read_text().splitlines()
    header, rows = json.loads(lines[0]), [json.loads(line) for line in lines[1:]]
    assert header["header"]["grid"] == 5
    assert len(rows) == 25 * 7
    assert len({(tuple(r["cell"]), r["k"]) for r in rows}) == 25 * 7


def test_flat_field_passes_in_most_seeds(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_flat=FLAT_TEST)
    codes = [
        pytester.runpytest("-p", "no:xdist", f"--pbs-seed={seed}", "--pbs-permutations=199").ret
        for seed in range(6)
    ]
    assert all(code in (0, 1) for code in codes)
    assert codes.count(0) >= 5, codes


def test_report_reproduced_by_analyze(pytester: pytest.Pytester, plugin_args: list[str]) -> None:
    pytester.makepyfile(test_hot=HOT_SPOT_TEST.format(marker_extra=", k=8"))
    out = pytester.path / "rep"
    pytester.runpytest_subprocess(*plugin_args, "--pbs-seed=11", f"--pbs-report={out}")
    plugin_report = _report(out)
    analysed = pytester.path / "analysed.json"
    log = out / "test_hot__test_policy.rollouts.jsonl"
    assert cli_main(["analyze", str(log), "--json", str(analysed), "--quiet"]) == 0
    again = json.loads(analysed.read_text())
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
        assert again[key] == plugin_report[key], key


def test_items_per_cell_and_precedence(pytester: pytest.Pytester) -> None:
    pytester.makeini("[pytest]\npbs_grid = 4\npbs_k = 2\n")
    pytester.makepyfile(
        test_grid="""
import pytest

@pytest.mark.pbs(workspace=(0, 1, 0, 1))
def test_default(pbs_cell):
    assert len(pbs_cell.positions) == pbs_cell.settings.k
    for p in pbs_cell.positions:
        x0, x1, y0, y1 = pbs_cell.bounds
        assert x0 <= p.x <= x1 and y0 <= p.y <= y1
        pbs_cell.record(p, failed=False)

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=2)
def test_marker(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=False)
"""
    )
    ini_only = pytester.runpytest("-p", "no:xdist", "--collect-only", "-q")
    ini_only.stdout.fnmatch_lines(["*test_default[[]r3c3[]]*", "*test_marker[[]r1c1[]]*"])
    assert "test_default[r4c0]" not in ini_only.stdout.str()
    # command line beats ini; marker beats command line
    cmd = pytester.runpytest("-p", "no:xdist", "--pbs-grid=3", "-q")
    cmd.assert_outcomes(passed=9 + 4)


@pytest.mark.parametrize(
    ("args", "marker", "expected"),
    [
        (["--pbs-grid=0"], "", "*invalid grid '0' from command-line option --pbs-grid*"),
        (["--pbs-alpha=2"], "", "*invalid alpha '2' from command-line option --pbs-alpha*"),
        (
            ["--pbs-select=best"],
            "",
            "*invalid selection 'best' from command-line option --pbs-select*",
        ),
        ([], ", k=0", "*invalid k 0 from marker argument k= of test_bad.py::test_policy*"),
        ([], ", colour=1", "*unknown argument(s) colour in @pytest.mark.pbs*"),
    ],
)
def test_invalid_values_name_their_origin(
    pytester: pytest.Pytester, args: list[str], marker: str, expected: str
) -> None:
    pytester.makepyfile(test_bad=HOT_SPOT_TEST.format(marker_extra=marker))
    result = pytester.runpytest_subprocess("-p", "no:xdist", *args)
    assert result.ret == pytest.ExitCode.USAGE_ERROR, result.stdout.str() + result.stderr.str()
    output = result.stdout.str() + result.stderr.str()
    assert "Traceback" not in output
    # option errors stop pytest at start-up (stderr); marker errors surface at collection
    (result.stdout if marker else result.stderr).fnmatch_lines([expected])


def test_invalid_marker_value_under_xdist_is_a_usage_error(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_bad=HOT_SPOT_TEST.format(marker_extra=", grid=-1"))
    result = pytester.runpytest_subprocess("-n", "2")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert "invalid grid -1 from marker argument grid=" in result.stdout.str()


def test_inverted_workspace_is_a_usage_error(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_inv="""
import pytest

@pytest.mark.pbs(workspace=(1.0, 0.0, 0.0, 1.0))
def test_policy(pbs_cell):
    pass
"""
    )
    result = pytester.runpytest("-p", "no:xdist")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stdout.fnmatch_lines(["*marker argument workspace= of test_inv.py::test_policy*"])


def test_error_outcomes_are_counted_apart(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_err="""
import pytest

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=2, k=3)
def test_policy(pbs_cell):
    for p in pbs_cell.positions:
        if pbs_cell.row == 0 and pbs_cell.col == 0 and p.k == 0:
            pbs_cell.record(p, failed=False, error="RuntimeError: simulator exploded")
        else:
            pbs_cell.record(p, failed=False, steps=5)
"""
    )
    out = pytester.path / "rep"
    result = pytester.runpytest("-p", "no:xdist", f"--pbs-report={out}")
    assert result.ret == 0
    report = _report(out)
    assert report["n_errors"] == 1
    assert report["n_rollouts"] == 11
    assert report["cells"][0]["n_errors"] == 1 and report["cells"][0]["n"] == 2


def test_a_crashing_cell_does_not_stop_the_others(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_crash="""
import pytest

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=2, k=3)
def test_policy(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=False)
        if pbs_cell.row == 1 and pbs_cell.col == 1:
            raise RuntimeError("rollout crashed")
"""
    )
    out = pytester.path / "rep"
    result = pytester.runpytest("-p", "no:xdist", f"--pbs-report={out}")
    result.assert_outcomes(passed=3, failed=1)
    assert _report(out)["n_rollouts"] == 3 * 3 + 1


def test_a_test_that_records_nothing_fails_the_gate(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_none="""
import pytest

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=2, k=2)
def test_policy(pbs_cell):
    pass
"""
    )
    result = pytester.runpytest("-p", "no:xdist")
    assert result.ret == 1
    result.stdout.fnmatch_lines(["*no rollout was recorded*"])


def test_random_seed_is_printed_and_reproduces(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_hot=HOT_SPOT_TEST.format(marker_extra=", k=3, grid=3"))
    result = pytester.runpytest("-p", "no:xdist", "--pbs-seed=random")
    header = next(line for line in result.outlines if line.startswith("pbs: seed"))
    seed = int(header.split()[2])
    result.stdout.fnmatch_lines([f"*seed {seed}; reproduce: pytest*--pbs-seed={seed}*"])


def test_infeasible_cell_is_reported(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_feas="""
import pytest

def feasible(x, y):
    return not (x < 0.5 and y < 0.5)

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=2, k=2, feasible=feasible)
def test_policy(pbs_cell):
    for p in pbs_cell.positions:
        assert feasible(p.x, p.y)
        pbs_cell.record(p, failed=False)
"""
    )
    out = pytester.path / "rep"
    result = pytester.runpytest("-p", "no:xdist", f"--pbs-report={out}")
    assert result.ret == 0
    report = _report(out)
    assert report["cells"][0]["feasible"] is False and report["cells"][0]["n"] == 0
    result.stdout.fnmatch_lines(["*xx*"])
