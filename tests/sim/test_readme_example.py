"""The README's "Writing a PBS test" example as written, on the bundled tabletop scene: its
marker gives neither ``workspace=`` nor ``feasible=``, so ``pbs_cell.run`` takes the scene's
own and no placement is rejected (with the README's old workspace and no ``feasible=``, 11.6%
of a 7 x 7, K = 20 run's placements were rejected, over the 10% error limit).

The policy is the scene's scripted expert in place of a checkpoint (the example's subject is
the marker and ``run``, not the policy), on a 3 x 3 grid with K = 2 to stay quick.
"""

from __future__ import annotations

import json

import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

README_TEST = """
from functools import partial

import pytest

from pytest_pbs import PbsCell, load_scene
from pytest_pbs.sim.expert import SceneExperts

SCENE = partial(load_scene, "tabletop", image_size=64)

@pytest.mark.pbs
def test_policy_has_no_blind_spot(pbs_cell: PbsCell) -> None:
    pbs_cell.run(scene=SCENE, policy=SceneExperts)
"""


def test_the_readme_example_runs_on_the_bundled_scene(pytester: pytest.Pytester) -> None:
    pytest.importorskip("mujoco")
    from pytest_pbs.sim import load_scene

    pytester.makepyfile(test_readme=README_TEST)
    out = pytester.path / "report"
    result = pytester.runpytest_subprocess(
        "-p", "no:xdist", "--pbs-grid=3", "--pbs-k=2", f"--pbs-report={out}"
    )
    assert result.ret in (0, 1), result.stdout.str()
    report = json.loads(next(out.glob("*.report.json")).read_text())
    scene = load_scene("tabletop", cameras=())
    assert report["workspace"] == list(scene.workspace.as_tuple())
    assert report["n_errors"] == 0 and report["n_rollouts"] == 18
    assert not any("set-up is broken" in r for r in report["verdict"]["reasons"])
