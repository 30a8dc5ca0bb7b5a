"""The LIBERO expert's rotation helpers, against scipy's ``Rotation`` (no simulator needed)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pytest_pbs.sim.libero.expert import _matrix_to_axis_angle, axis_angle_to_matrix


@pytest.mark.parametrize("seed", range(5))
def test_axis_angle_to_matrix_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(50):
        vec = rng.normal(size=3) * rng.uniform(0.0, 3.0)
        expected = Rotation.from_rotvec(vec).as_matrix()
        np.testing.assert_allclose(axis_angle_to_matrix(vec), expected, atol=1e-12)


def test_matrix_to_axis_angle_round_trip() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        vec = rng.normal(size=3)
        vec *= rng.uniform(0.0, 3.1) / np.linalg.norm(vec)
        back = _matrix_to_axis_angle(Rotation.from_rotvec(vec).as_matrix())
        np.testing.assert_allclose(back, vec, atol=1e-7)
    np.testing.assert_array_equal(_matrix_to_axis_angle(np.eye(3)), np.zeros(3))


def test_half_turn_keeps_its_angle() -> None:
    """At pi the antisymmetric part vanishes: the axis comes from the diagonal."""
    rot = Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix()
    back = _matrix_to_axis_angle(rot)
    assert np.isclose(np.linalg.norm(back), np.pi)
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), rot, atol=1e-9)
