"""Beyond position: does the bundled policy's blind spot depend on *what* the distractor is, or
on where the camera stands?

Each test crosses the grid with one factor of the tabletop scene (``factors=`` of the marker);
every (level, cell) is one item, and ``pbs_cell.run`` builds the scene with the item's level
(``load_scene("tabletop", image_size=64, distractor="green_cylinder")``). Besides one report
per level, the plugin writes ``<stem>.factors.json`` / ``.factors.html``: a failure-rate map per
level on one colour scale and the tests of whether the factor changes the failure rate and
whether it does so differently across the table.

Selected only when named or with ``--pbs-factors`` (so ``make demo`` runs the main job alone)::

    pytest examples/test_factors.py --pbs-grid=7 -n 2 --pbs-batch=8 --pbs-report=pbs-report
"""

from __future__ import annotations

from typing import Any

import pytest
from test_bundled_policy import WORKSPACE, tabletop_feasible

from pytest_pbs import PbsCell

#: The orange look-alike of the training data, a second look-alike (crimson, closer to the
#: target's red) and a clearly different object (a green cylinder).
DISTRACTORS = ["orange_cube", "crimson_cube", "green_cylinder"]
BOUNDS = (WORKSPACE.xmin, WORKSPACE.xmax, WORKSPACE.ymin, WORKSPACE.ymax)


@pytest.mark.pbs(workspace=BOUNDS, feasible=tabletop_feasible, factors={"distractor": DISTRACTORS})
def test_distractor_identity(pbs_cell: PbsCell, scene_factory: Any, policy_factory: Any) -> None:
    """Which distractor: the blind spot of a look-alike should not follow a green cylinder."""
    pbs_cell.run(scene=scene_factory, policy=policy_factory)


@pytest.mark.pbs(workspace=BOUNDS, feasible=tabletop_feasible, factors={"camera_yaw": (-10, 10, 3)})
def test_camera_yaw(pbs_cell: PbsCell, scene_factory: Any, policy_factory: Any) -> None:
    """The front camera turned by -10, 0 and +10 degrees about the table point it looks at."""
    pbs_cell.run(scene=scene_factory, policy=policy_factory)


#: Where the distractor stands for the view-angle map: out of the way, behind the cube.
FIXED = (-0.20, 0.20)


@pytest.mark.pbs(
    workspace=(FIXED[0] - 0.005, FIXED[0] + 0.005, FIXED[1] - 0.005, FIXED[1] + 0.005),
    grid=1,
    k=8,
    factors={"camera_yaw": (-10, 10, 3), "camera_pitch": (-8, 8, 3)},
)
def test_view_angle_map(pbs_cell: PbsCell, scene_factory: Any, policy_factory: Any) -> None:
    """A map over camera yaw x pitch instead of x and y: the distractor fixed (one 1 cm cell),
    every (yaw, pitch) one cell of the factors' 3 x 3 map in ``<stem>.factors.json``."""
    pbs_cell.run(scene=scene_factory, policy=policy_factory)
