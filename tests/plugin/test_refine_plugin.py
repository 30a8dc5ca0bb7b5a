"""The ``refine`` strategy under the plugin: four stages, sub-cell positions, same under xdist."""

from __future__ import annotations

import json

import pytest

from pytest_pbs.cli import main
from pytest_pbs.core.files import read_json_document

# Test double: a synthetic failure field whose hot spot's edges cut through grid cells.
TEST = """
import numpy as np
import pytest

def synthetic_failure_probability(x, y):
    return 0.8 if (0.27 <= x <= 0.6 and 0.33 <= y <= 0.62) else 0.1

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), k=10)
def test_policy(pbs_cell):
    for p in pbs_cell.positions:
        rng = np.random.default_rng(p.seed)
        failed = rng.random() < synthetic_failure_probability(p.x, p.y)
        pbs_cell.record(p, failed=bool(failed))
"""

STEM = "test_s__test_policy"


def _log(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()[1:]]


def _run_all_stages(pytester: pytest.Pytester, out, args: list[str]) -> list:
    results = []
    for _ in range(4):
        results.append(
            pytester.runpytest_subprocess(*args, "--pbs-strategy=refine", f"--pbs-report={out}")
        )
    return results


def test_refine_runs_in_four_stages_identically_in_every_mode(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_s=TEST)
    logs, reports = [], []
    for name, args in (("a", ["-p", "no:xdist"]), ("b", ["-n", "0"]), ("c", ["-n", "2"])):
        out = pytester.path / name
        results = _run_all_stages(pytester, out, args)
        assert [r.ret for r in results] == [0, 0, 0, 1]  # the hot spot fails the last stage
        results[0].stdout.fnmatch_lines(["*stage 1 of 4 of strategy 'refine' done*"])
        results[3].stdout.fnmatch_lines(
            ["*below the grid (leaves down to 14 x 14): * region(s)", "*leaf region 1: *"]
        )
        logs.append(_log(out / f"{STEM}.rollouts.jsonl"))
        report = read_json_document(out / f"{STEM}.report.json", "report")
        reports.append(report)
    assert logs[0] == logs[1] == logs[2]
    assert len(logs[0]) == 490  # the whole budget, Q = N^2 K
    for report in reports[1:]:
        assert report["leaves"] == reports[0]["leaves"]
        assert report["leaf_regions"] == reports[0]["leaf_regions"]
    report = reports[0]
    # `pytest-pbs analyze` on the rollout log replays the splits and reproduces the leaves
    again = pytester.path / "again.json"
    assert main(
        ["analyze", str(pytester.path / "a" / f"{STEM}.rollouts.jsonl"), "--json", str(again)]
    ) in (0, 1)
    replayed = read_json_document(again, "report")
    assert replayed["leaves"] == report["leaves"]
    assert replayed["leaf_regions"] == report["leaf_regions"]
    assert report["resolution"]["max_level"] == 1
    levels = {leaf["level"] for leaf in report["leaves"]}
    assert levels == {0, 1}
    assert sum(leaf["n"] for leaf in report["leaves"]) == report["n_rollouts"]
    assert report["leaf_regions"], "the hot spot is found at leaf resolution"
    # Every selected leaf overlaps the synthetic hot spot's box.
    for leaf in report["leaves"]:
        if leaf["selected"]:
            x0, x1, y0, y1 = leaf["bounds"]
            assert x1 > 0.27 and x0 < 0.6 and y1 > 0.33 and y0 < 0.62, leaf


def test_refine_positions_lie_in_their_leaves(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_s=TEST)
    out = pytester.path / "rep"
    for _ in range(2):
        pytester.runpytest_subprocess(
            "-p", "no:xdist", "--pbs-strategy=refine", f"--pbs-report={out}"
        )
    stage1 = [r for r in _log(out / f"{STEM}.stage1.rollouts.jsonl")]
    assert stage1 and all(
        r.get("stage") == 1 or r.get("extra", {}).get("stage") == 1 for r in stage1
    )
    # Stage 1 samples only inside split cells, each split cell's four children alike.
    per_child: dict[tuple[int, int], int] = {}
    for r in stage1:
        key = (int(r["y"] * 14), int(r["x"] * 14))
        per_child[key] = per_child.get(key, 0) + 1
    coarse = {(row // 2, col // 2) for row, col in per_child}
    assert len(per_child) == 4 * len(coarse)
    assert len(coarse) < 49
