"""The scripted expert as the policy of a 7x7, K = 4 PBS run under the plugin with -n 2.

Where the distractor physically blocks the expert (right beside the red cube), the expert may
fail; the run must complete and report it (recorded, not hidden).
"""

from __future__ import annotations

import json

import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

EXPERT_TEST = """
import pytest
from pytest_pbs.run.rollout import run_rollout
from pytest_pbs.sim import load_scene

SCENE = load_scene("tabletop", cameras=())

@pytest.fixture(scope="session")
def scene():
    return load_scene("tabletop", cameras=())

@pytest.mark.pbs(workspace=SCENE.workspace, feasible=SCENE.is_feasible, k=4)
def test_expert(pbs_cell, scene):
    pbs_cell.label(scene=scene, policy="scripted expert")
    expert = scene.expert()
    for position in pbs_cell.positions:
        result = run_rollout(scene, expert, position)
        if result.error is not None:
            pbs_cell.record(position, failed=False, error=result.error)
        else:
            pbs_cell.record(position, failed=result.failed, steps=result.steps)
"""


def test_expert_pbs_run_completes_under_xdist(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_expert_pbs=EXPERT_TEST)
    out = pytester.path / "rep"
    result = pytester.runpytest_subprocess("-n", "2", "--pbs-grid=7", f"--pbs-report={out}")
    assert result.ret in (0, 1), result.stdout.str()
    report = json.loads((out / "test_expert_pbs__test_expert.report.json").read_text())
    feasible = [c for c in report["cells"] if c["feasible"]]
    assert report["n_rollouts"] + report["n_errors"] == 4 * len(feasible)
    assert report["fr"] < 0.1  # the expert fails only where it is physically blocked
    failing = [c for c in report["cells"] if c["failures"]]
    target_x, target_y = 0.0, -0.12
    for cell in failing:  # any failure happens near the red cube
        x0, x1, y0, y1 = cell["bounds"]
        assert x0 - 0.15 < target_x < x1 + 0.15 and y0 - 0.15 < target_y < y1 + 0.15, cell
    assert (out / "test_expert_pbs__test_expert.html").is_file()
