"""The scene interface a policy, the rollout runner and the plugin talk to, and what scenes share.

The interface (the :class:`Scene` protocol, the observation keys, the world-frame coordinates)
is :mod:`pytest_pbs.core.interfaces`, re-exported here; this module adds the helpers the
scenes have in common: top-view pixels, factor ranges and moving a fixed camera.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.interfaces import (
    STATE_KEY,
    TASK_KEY,
    Observation,
    PlacementRejected,
    Scene,
    SimulationError,
    image_key,
)
from pytest_pbs.errors import PbsInputError

if TYPE_CHECKING:
    import mujoco

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "STATE_KEY",
    "TASK_KEY",
    "Observation",
    "PlacementRejected",
    "Scene",
    "SimulationError",
    "check_factor_range",
    "image_key",
    "orbit_camera",
    "top_view_pixels",
]


def top_view_pixels(
    extent: tuple[float, float, float, float], x: float, y: float, size: int
) -> tuple[float, float]:
    """Map world ``(x, y)`` to ``(column, row)`` pixels of a ``size x size`` top view.

    Parameters
    ----------
    extent
        ``(xmin, xmax, ymin, ymax)`` covered by the image; image right is +x, image up is +y.
    x, y
        World point (metres).
    size
        Image side in pixels.
    """
    xmin, xmax, ymin, ymax = extent
    col = (x - xmin) / (xmax - xmin) * size
    row = (ymax - y) / (ymax - ymin) * size
    return (float(col), float(row))


#: Ranges the camera-pose factors of the scenes accept (degrees, degrees, distance factor).
CAMERA_LIMITS = {
    "camera_yaw": (-90.0, 90.0),
    "camera_pitch": (-35.0, 45.0),
    "camera_distance": (0.5, 2.0),
}


def check_factor_range(scene: str, name: str, value: float, low: float, high: float) -> float:
    """``value`` as a float if finite and in ``[low, high]``, else a :class:`PbsInputError`."""
    number = float(value)
    if not (np.isfinite(number) and low <= number <= high):
        raise PbsInputError(f"{name}={value!r} for scene {scene!r} is outside [{low:g}, {high:g}]")
    return number


def orbit_camera(
    model: object,
    camera: str,
    yaw: float,
    pitch: float,
    distance: float,
    plane_z: float = 0.0,
    *,
    scene: str = "scene",
) -> None:
    """Move a fixed camera of a MuJoCo model around the point it looks at, in place.

    The point is where the camera's view axis meets the plane ``z = plane_z`` (the table top).
    The camera keeps looking at it, with the image's up direction towards +z.

    Parameters
    ----------
    model
        A ``mujoco.MjModel`` (``cam_pos`` / ``cam_quat`` are changed).
    camera
        The camera's name; it must be fixed to the world body.
    yaw
        Degrees about the vertical axis through the point (positive: counter-clockwise seen
        from above).
    pitch
        Degrees added to the camera's elevation above the plane.
    distance
        Factor on the camera's distance from the point.
    plane_z
        Height of the plane.
    scene
        Named in errors.

    Raises
    ------
    PbsInputError
        For a value outside :data:`CAMERA_LIMITS`, an unknown camera, one on a moving body, or
        one that does not look down at the plane.
    """
    import mujoco

    for name, value in zip(CAMERA_LIMITS, (yaw, pitch, distance), strict=True):
        check_factor_range(scene, name, value, *CAMERA_LIMITS[name])
    if (yaw, pitch, distance) == (0.0, 0.0, 1.0):
        return
    m: mujoco.MjModel = model
    cam = _world_fixed_camera(m, camera, scene)
    pos = np.array(m.cam_pos[cam], dtype=float)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.cam_quat[cam])
    forward = -rot.reshape(3, 3)[:, 2]
    if forward[2] >= -1e-6 or pos[2] <= plane_z:
        raise PbsInputError(f"camera {camera!r} of scene {scene!r} does not look down at the table")
    look_at = pos + forward * ((plane_z - pos[2]) / forward[2])
    new_pos = _orbited(pos, look_at, yaw, pitch, distance)
    m.cam_pos[cam] = new_pos
    m.cam_quat[cam] = _looking_at(new_pos, look_at)


def _world_fixed_camera(model: mujoco.MjModel, camera: str, scene: str) -> int:
    """The id of ``camera``, which must exist and be fixed to the world body."""
    import mujoco

    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam < 0:
        raise PbsInputError(f"scene {scene!r} has no camera {camera!r} to move")
    if int(model.cam_bodyid[cam]) != 0:
        raise PbsInputError(
            f"camera {camera!r} of scene {scene!r} rides on a body: only a world-fixed camera "
            "can be moved by camera_yaw / camera_pitch / camera_distance"
        )
    return int(cam)


def _orbited(
    pos: FloatArray, look_at: FloatArray, yaw: float, pitch: float, distance: float
) -> FloatArray:
    """``pos`` turned ``yaw`` degrees about the vertical through ``look_at``, raised ``pitch``
    degrees and moved ``distance`` times as far from it."""
    offset = pos - look_at
    length = float(np.linalg.norm(offset))
    azimuth = np.arctan2(offset[1], offset[0]) + np.radians(yaw)
    elevation = np.arcsin(offset[2] / length) + np.radians(pitch)
    return look_at + length * distance * np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ]
    )


def _looking_at(pos: FloatArray, look_at: FloatArray) -> FloatArray:
    """The quaternion of a camera at ``pos`` looking at ``look_at``, image up towards +z."""
    import mujoco

    z_axis = (pos - look_at) / np.linalg.norm(pos - look_at)
    x_axis = np.cross(-z_axis, [0.0, 0.0, 1.0])
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.column_stack([x_axis, y_axis, z_axis]).reshape(-1))
    return quat
