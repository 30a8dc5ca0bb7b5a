"""robosuite Lift with a distractor, behind the same Scene interface (slow: robosuite builds)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from pytest_pbs.run.rollout import run_rollout
from pytest_pbs.sim import PlacementRejected, Scene, load_scene

pytestmark = [pytest.mark.sim, pytest.mark.slow]


@pytest.fixture(scope="module")
def lift() -> Iterator[Scene]:
    pytest.importorskip("robosuite")
    scene = load_scene("robosuite-lift")
    yield scene
    scene.close()


def test_interface_and_observation(lift) -> None:
    assert isinstance(lift, Scene)
    obs = lift.reset((0.15, 0.12), seed=0)
    assert obs["observation.state"].shape == (9,)
    assert obs["observation.state"].dtype == np.float32
    image = obs["observation.images.agentview"]
    assert image.shape == (84, 84, 3) and image.dtype == np.uint8
    assert image.std() > 5  # a real picture, not a blank or corrupted buffer
    pos = lift.distractor_position()
    assert pos is not None and abs(pos[0] - 0.15) < 0.003 and abs(pos[1] - 0.12) < 0.003


def test_feasibility(lift) -> None:
    assert not lift.is_feasible(0.0, 0.0)
    assert not lift.is_feasible(0.5, 0.0)
    assert lift.is_feasible(0.15, 0.15)
    assert lift.is_feasible(0.15, 0.15)
    with pytest.raises(PlacementRejected):
        lift.reset((0.0, 0.0), seed=0)


def test_determinism(lift) -> None:
    def drive() -> np.ndarray:
        obs = lift.reset((0.15, -0.1), seed=3)
        expert = lift.expert()
        for _ in range(15):
            obs, _ = lift.step(expert.select_action(obs))
        return lift.physics_state()

    np.testing.assert_array_equal(drive(), drive())


def test_expert_lifts_the_cube(lift) -> None:
    results = [run_rollout(lift, lift.expert(), (0.15, 0.15), seed=s) for s in range(3)]
    assert all(r.error is None for r in results), [r.error for r in results]
    assert all(r.success for r in results)


def test_top_view_shows_distractor(lift) -> None:
    lift.reset((0.15, 0.12), seed=0)
    image = lift.top_view(256)
    assert image.shape == (256, 256, 3)
    col, row = lift.world_to_top_view_pixels(0.15, 0.12, 256)
    r, g, b = image[int(row), int(col)].astype(int)
    assert g > r + 60 and g > b + 60
    # camera observations still render correctly after the top view
    obs = lift.reset((0.15, 0.12), seed=0)
    assert obs["observation.images.agentview"].std() > 5
