"""The main job: where on the table does the orange look-alike cube make the policy fail?

Run ``pytest --pbs-grid=7 examples/ -n 2 --pbs-report=pbs-report`` (or ``make demo``): 49
cells x K = 20 rollouts; ``--pbs-batch=8`` steps 8 scenes in lockstep per worker with one
batched policy call per step. Written with pytest-pbs's public API only.
"""

from __future__ import annotations

import os
from functools import cache
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

from pytest_pbs import PbsCell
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
def test_policy_has_no_blind_spot(
    pbs_cell: PbsCell, scene_factory: Any, policy_factory: Any
) -> None:
    """One rollout per seeded distractor position of this cell, run and recorded by the plugin.

    In the control arm of ``--pbs-control`` the plugin removes the distractor itself.
    """
    pbs_cell.run(scene=scene_factory, policy=policy_factory)
