"""The tabletop scene's factors: distractor identity, camera pose and light."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from pytest_pbs.errors import PbsInputError
from pytest_pbs.sim import load_scene
from pytest_pbs.sim.tabletop import DISTRACTORS

pytestmark = pytest.mark.sim

SPOT = (0.08, 0.05)
FRONT = "observation.images.front"


def _image(**factors: object) -> tuple[np.ndarray, object]:
    scene = load_scene("tabletop", image_size=48, **factors)
    try:
        return scene.reset(SPOT, seed=2)[FRONT].astype(int), scene
    finally:
        scene.close()


def test_defaults_leave_the_model_as_the_mjcf_has_it() -> None:
    plain = load_scene("tabletop", image_size=48)
    named = load_scene(
        "tabletop",
        image_size=48,
        distractor="orange_cube",
        camera_yaw=0.0,
        camera_pitch=0,
        camera_distance=1.0,
        light=1.0,
    )
    try:
        np.testing.assert_array_equal(plain.model.cam_pos, named.model.cam_pos)
        np.testing.assert_array_equal(plain.model.cam_quat, named.model.cam_quat)
        np.testing.assert_array_equal(
            plain.reset(SPOT, seed=2)[FRONT], named.reset(SPOT, seed=2)[FRONT]
        )
    finally:
        plain.close()
        named.close()


@pytest.mark.parametrize(
    "factors",
    [
        {"distractor": "crimson_cube"},
        {"distractor": "green_cylinder"},
        {"camera_yaw": 10.0},
        {"camera_pitch": -8.0},
        {"camera_distance": 1.2},
        {"light": 0.6},
    ],
)
def test_each_factor_changes_the_image_not_the_physics_feasibility(factors: dict) -> None:
    base, _ = _image()
    changed, _ = _image(**factors)
    assert np.abs(base - changed).mean() > 0.05
    reference = load_scene("tabletop", cameras=())
    other = load_scene("tabletop", cameras=(), **factors)
    try:
        points = [(-0.2, -0.2), (0.0, -0.12), (0.1, 0.05), (0.15, -0.2), (-0.05, 0.1)]
        assert [reference.is_feasible(*p) for p in points] == [
            other.is_feasible(*p) for p in points
        ]
    finally:
        reference.close()
        other.close()


def test_camera_yaw_orbits_the_point_it_looks_at() -> None:
    base = load_scene("tabletop", cameras=())
    turned = load_scene("tabletop", cameras=(), camera_yaw=20.0)
    try:
        cam = base.model.camera("front").id

        def look_at(model: mujoco.MjModel) -> np.ndarray:
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, model.cam_quat[cam])
            forward = -rot.reshape(3, 3)[:, 2]
            pos = model.cam_pos[cam]
            return pos + forward * (-pos[2] / forward[2])

        np.testing.assert_allclose(look_at(base.model), look_at(turned.model), atol=1e-9)
        assert turned.model.cam_pos[cam][2] == pytest.approx(base.model.cam_pos[cam][2])
        assert np.degrees(np.arctan2(*turned.model.cam_pos[cam][[1, 0]])) > 5
    finally:
        base.close()
        turned.close()


def test_distractor_identities() -> None:
    scene = load_scene("tabletop", cameras=(), distractor="green_cylinder")
    try:
        gid = scene.model.geom("distractor").id
        assert scene.model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_CYLINDER
        scene.reset(SPOT, seed=1)
        assert scene.distractor_position()[2] == pytest.approx(0.02, abs=0.003)  # stands put
    finally:
        scene.close()
    assert set(DISTRACTORS) == {"orange_cube", "crimson_cube", "green_cylinder"}


@pytest.mark.parametrize(
    ("factors", "named"),
    [
        ({"distractor": "red_mug"}, "unknown distractor 'red_mug'"),
        ({"camera_yaw": 120}, "camera_yaw=120"),
        ({"camera_distance": 0.1}, "camera_distance=0.1"),
        ({"light": -1}, "light=-1"),
    ],
)
def test_bad_factor_values_name_the_value(factors: dict, named: str) -> None:
    with pytest.raises(PbsInputError, match=named):
        load_scene("tabletop", cameras=(), **factors)
