"""The main job: where on the table does the orange look-alike cube make the policy fail?

Run ``pytest --pbs-grid=7 examples/ -n 2 --pbs-report=pbs-report`` (or ``make demo``): 49
cells x K = 20 rollouts. Written with pytest-pbs's public API only.
"""

from __future__ import annotations

import os
from functools import cache
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

from pytest_pbs import PbsCell
from pytest_pbs.rollout import run_rollout
from pytest_pbs.sim import load_scene


@cache
def _feasibility_scene() -> Any:
    # A camera-less copy of the scene: placement checks need physics only.
    return load_scene("tabletop", cameras=())


def tabletop_feasible(x: float, y: float) -> bool:
    """Whether the scene admits the distractor at ``(x, y)``."""
    return bool(_feasibility_scene().is_feasible(x, y))


WORKSPACE = _feasibility_scene().workspace


@pytest.mark.pbs(
    workspace=(WORKSPACE.xmin, WORKSPACE.xmax, WORKSPACE.ymin, WORKSPACE.ymax),
    feasible=tabletop_feasible,
)
def test_policy_has_no_blind_spot(pbs_cell: PbsCell, scene: Any, policy: Any) -> None:
    """Run one rollout per seeded distractor position of this cell and record the outcome."""
    pbs_cell.label(scene=scene, policy=policy.path)
    for position in pbs_cell.positions:
        result = run_rollout(scene, policy, position)
        if result.error is not None:
            pbs_cell.record(position, failed=False, error=result.error, steps=result.steps)
        else:
            pbs_cell.record(position, failed=result.failed, steps=result.steps)
