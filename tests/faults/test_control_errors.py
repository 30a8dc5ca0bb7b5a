"""``--pbs-control``'s error outcomes are reported where the distractor arm's are: the report
JSON, the rollout log (tagged ``"arm": "control"``) and the HTML report."""

from __future__ import annotations

import json

import pytest

PROJECT = """
import numpy as np
import pytest


class synthetic_Scene:
    '''Test double: fails from the seed; with the distractor removed, every other reset
    raises (a control arm that errors).'''

    name = "synthetic_control"
    horizon = 3

    def reset(self, xy, seed):
        if xy is None and seed % 2:
            raise RuntimeError("synthetic control-arm reset failure")
        self.rng = np.random.default_rng(seed)
        return {"observation.state": np.zeros(1)}

    def step(self, action):
        return {"observation.state": np.zeros(1)}, True

    def success(self):
        return bool(self.rng.random() > 0.3)

    def top_view(self, size=512):
        return np.full((size, size, 3), 90, dtype=np.uint8)

    def top_view_extent(self):
        return (0.0, 1.0, 0.0, 1.0)


class synthetic_Policy:
    def reset(self):
        pass

    def select_action(self, observation):
        return np.zeros(1)


@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), feasible=lambda x, y: True, grid=2, k=4)
def test_policy(pbs_cell):
    pbs_cell.run(scene=synthetic_Scene, policy=synthetic_Policy)
"""


def test_control_arm_errors_reach_the_report_the_log_and_the_html(
    pytester: pytest.Pytester,
) -> None:
    pytester.makepyfile(test_control=PROJECT)
    out = pytester.path / "report"
    result = pytester.runpytest_subprocess(
        "-p", "no:xdist", "--pbs-control", f"--pbs-report={out}", "--pbs-max-error-rate=1"
    )
    assert result.ret in (0, 1), result.stdout.str()
    report = json.loads((out / "test_control__test_policy.report.json").read_text())
    control = report["control"]
    assert control["n_errors"] > 0 and len(control["errors"]) == control["n_errors"]
    assert {e["error"] for e in control["errors"]} == {
        "RuntimeError: synthetic control-arm reset failure"
    }
    assert all(e["seed"] % 2 == 1 and "k" in e for e in control["errors"])
    lines = (out / "test_control__test_policy.rollouts.jsonl").read_text().splitlines()[1:]
    tagged = [json.loads(line) for line in lines if '"arm": "control"' in line]
    assert len(tagged) == control["n_errors"]
    assert all(r["error"].startswith("RuntimeError") for r in tagged)
    html = (out / "test_control__test_policy.html").read_text()
    assert "No error outcomes" not in html
    assert f"{control['n_errors']} rollout(s) of the <b>control arm</b>" in html
    assert "synthetic control-arm reset failure" in html
