"""The scripted LIBERO expert: it solves a libero_spatial and a libero_object task (floor scene)."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError  # noqa: E402
from pytest_pbs.run.rollout import run_rollout  # noqa: E402
from pytest_pbs.sim import load_scene  # noqa: E402
from pytest_pbs.sim.libero import ensure_libero_config  # noqa: E402

try:
    ensure_libero_config()
except PbsMissingExtraError as exc:
    pytest.skip(f"LIBERO lives in its own venv: make setup-libero ({exc})", allow_module_level=True)


@pytest.mark.parametrize(
    ("suite", "pick", "target"),
    [
        ("libero_spatial", "akita_black_bowl_1", "plate_1"),
        ("libero_object", "alphabet_soup_1", "basket_1"),
    ],
)
def test_expert_solves_the_task(suite: str, pick: str, target: str) -> None:
    scene = load_scene("libero", suite=suite, task_id=0, cameras=())
    try:
        assert (scene.pick_object, scene.place_target) == (pick, target)
        start = scene.object_position(pick)
        result = run_rollout(scene, scene.expert(), None, seed=0)
        assert result.error is None, result.error
        assert result.success, f"expert failed {suite} task 0 in {result.steps} steps"
        moved = scene.object_position(pick)
        assert np.linalg.norm(moved[:2] - start[:2]) > 0.05  # really carried there
    finally:
        scene.close()


def test_floor_scene_places_the_distractor() -> None:
    """libero_object's groceries stand on the floor (no table): placement works there too."""
    scene = load_scene("libero", suite="libero_object", task_id=0, cameras=())
    try:
        ws = scene.workspace
        assert -0.45 <= ws.xmin < ws.xmax <= 0.45 and -0.45 <= ws.ymin < ws.ymax <= 0.45
        spot = next(
            (float(x), float(y))
            for x in np.linspace(ws.xmin, ws.xmax, 9)
            for y in np.linspace(ws.ymin, ws.ymax, 9)
            if scene.is_feasible(float(x), float(y))
        )
        scene.reset(spot, seed=0)
        pos = scene.distractor_position()
        assert pos is not None and np.hypot(pos[0] - spot[0], pos[1] - spot[1]) < 0.02
    finally:
        scene.close()


def test_expert_refuses_a_task_that_is_no_pick_and_place() -> None:
    scene = load_scene("libero", suite="libero_goal", task_id=0, cameras=())
    try:
        assert scene.pick_object is None
        with pytest.raises(PbsInputError, match="pick-and-place only"):
            scene.expert()
    finally:
        scene.close()
