"""The tabletop's ``domain_shift`` option: off by default (the model is the MJCF's), a real
change of the image and the control when on, and still reproducible from the seed."""

from __future__ import annotations

import numpy as np
import pytest

from pytest_pbs.errors import PbsInputError
from pytest_pbs.sim import load_scene
from pytest_pbs.sim.domain_shift import SHIFTS, DomainShift

pytestmark = pytest.mark.sim


def _episode(scene, steps: int = 6) -> tuple[np.ndarray, np.ndarray]:
    obs = scene.reset((0.1, 0.05), seed=11)
    image = obs["observation.images.front"].copy()
    for _ in range(steps):
        scene.step(np.array([0.0, -0.1, 0.1, -1.0]))
    return image, scene.physics_state()


def test_off_is_the_mjcf_model_unchanged() -> None:
    with (
        load_scene("tabletop", image_size=32) as plain,
        load_scene("tabletop", image_size=32, domain_shift=None) as off,
        load_scene("tabletop", image_size=32, domain_shift="none") as named,
    ):
        a, b, c = _episode(plain), _episode(off), _episode(named)
        for other in (b, c):
            assert np.array_equal(a[0], other[0]) and np.array_equal(a[1], other[1])
        assert plain.model.ntex == 0
        assert np.array_equal(plain.model.cam_pos, off.model.cam_pos)


@pytest.mark.parametrize("name", sorted(SHIFTS))
def test_shift_changes_the_view_and_the_control_reproducibly(name: str) -> None:
    with (
        load_scene("tabletop", image_size=32) as plain,
        load_scene("tabletop", image_size=32, domain_shift=name) as shifted,
    ):
        image, state = _episode(plain)
        shifted_image, shifted_state = _episode(shifted)
        assert not np.array_equal(image, shifted_image)
        assert not np.array_equal(state, shifted_state)  # the control noise moved the hand
        again_image, again_state = _episode(shifted)
        assert np.array_equal(shifted_image, again_image)
        assert np.array_equal(shifted_state, again_state)
        assert shifted.model.ntex == (SHIFTS[name].table_texture is not None)
        # placement is physics only: the same positions are feasible
        for xy in [(0.1, 0.05), (-0.2, 0.2), (0.0, -0.12)]:
            assert plain.is_feasible(*xy) == shifted.is_feasible(*xy)


def test_a_custom_shift_and_a_bad_name() -> None:
    quiet = DomainShift("camera only", camera_offset=(0.02, 0.0, 0.0))
    with load_scene("tabletop", image_size=32, domain_shift=quiet) as scene:
        assert scene.model.ntex == 0
        obs = scene.reset(None, seed=0)
        assert obs["observation.images.front"].shape == (32, 32, 3)
    with pytest.raises(PbsInputError, match="unknown domain_shift 'moon'"):
        load_scene("tabletop", domain_shift="moon")
