"""The scene interface a policy, the rollout runner and the plugin talk to.

Observations follow LeRobot's naming so that a LeRobot policy reads them as they are:

``"observation.state"``
    1-D ``float32`` proprioception (never the object positions).
``"observation.images.<camera>"``
    ``uint8`` array ``H x W x 3`` for every camera in :attr:`Scene.camera_names`.
``"task"``
    The task instruction (a ``str``).

Coordinates are in the scene's world frame, in metres; ``(x, y)`` is a position on the table.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import Observation, Policy

__all__ = [
    "Observation",
    "PlacementRejected",
    "Scene",
    "SimulationError",
    "image_key",
    "top_view_pixels",
]

#: Key of the proprioceptive state in an observation.
STATE_KEY = "observation.state"
#: Key of the task instruction in an observation.
TASK_KEY = "task"


def image_key(camera: str) -> str:
    """The observation key of camera ``camera``'s image, ``"observation.images.<camera>"``."""
    return f"observation.images.{camera}"


class PlacementRejected(PbsInputError):
    """The distractor did not stay where it was put (it slid, tipped or landed on an object).

    Raised by :meth:`Scene.reset`; the rollout runner records it as an error outcome.
    """


class SimulationError(RuntimeError):
    """The simulator reached an invalid state (non-finite values, unstable contacts).

    Raised by :meth:`Scene.step`; the rollout runner records it as an error outcome.
    """


@runtime_checkable
class Scene(Protocol):
    """A manipulation task with one movable, task-irrelevant distractor object.

    Attributes
    ----------
    name : str
        Registry name of the scene (``"tabletop"``, ``"robosuite-lift"``).
    instruction : str
        The task instruction given to the policy (also ``observation["task"]``).
    workspace : Workspace
        The distractor workspace Omega (world frame, metres). Not every point of it is feasible:
        see :meth:`is_feasible`.
    horizon : int
        Default maximum number of control steps of a rollout.
    camera_names : tuple of str
        Cameras rendered into every observation as ``observation.images.<camera>``.
    action_dim : int
        Length of the action vector :meth:`step` expects.
    control_hz : float
        Control steps per simulated second.
    """

    name: str
    instruction: str
    workspace: Workspace
    horizon: int
    camera_names: tuple[str, ...]
    action_dim: int
    control_hz: float

    def is_feasible(self, x: float, y: float) -> bool:
        """Whether the distractor may be placed at ``(x, y)``: deterministic, seed-independent."""
        ...

    def reset(self, distractor_xy: tuple[float, float] | None, seed: int) -> Observation:
        """Start an episode with the distractor at ``distractor_xy`` (``None``: removed).

        Raises
        ------
        PlacementRejected
            If the distractor did not stay where it was placed after settling.
        """
        ...

    def step(self, action: np.ndarray) -> tuple[Observation, bool]:
        """Apply one control step; return the new observation and whether the episode ended.

        A scene may also define ``step_without_images(action)``: the same step with an
        observation without camera images, which the rollout runner uses for the steps whose
        observation the policy will not read (``reads_next_observation``).
        """
        ...

    def success(self) -> bool:
        """Whether the task is accomplished in the current state."""
        ...

    def top_view(self, size: int = 512) -> np.ndarray:
        """A ``uint8`` ``size x size x 3`` image of the table seen from above.

        Image right is +x and image up is +y; :meth:`top_view_extent` gives the world rectangle
        it covers, so ``imshow(img, extent=scene.top_view_extent())`` puts world coordinates on
        the axes.
        """
        ...

    def top_view_extent(self) -> tuple[float, float, float, float]:
        """World rectangle ``(xmin, xmax, ymin, ymax)`` covered by :meth:`top_view`."""
        ...

    def world_to_top_view_pixels(self, x: float, y: float, size: int = 512) -> tuple[float, float]:
        """Pixel coordinates ``(column, row)`` of world point ``(x, y)`` in :meth:`top_view`."""
        ...

    def expert(self) -> Policy:
        """A fresh scripted expert for this scene (uses privileged simulator state)."""
        ...

    def close(self) -> None:
        """Release renderers and simulator resources."""
        ...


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

    for name, value in (
        ("camera_yaw", yaw),
        ("camera_pitch", pitch),
        ("camera_distance", distance),
    ):
        check_factor_range(scene, name, value, *CAMERA_LIMITS[name])
    if (yaw, pitch, distance) == (0.0, 0.0, 1.0):
        return
    m: mujoco.MjModel = model  # type: ignore[assignment]
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam < 0:
        raise PbsInputError(f"scene {scene!r} has no camera {camera!r} to move")
    if int(m.cam_bodyid[cam]) != 0:
        raise PbsInputError(
            f"camera {camera!r} of scene {scene!r} rides on a body: only a world-fixed camera "
            "can be moved by camera_yaw / camera_pitch / camera_distance"
        )
    pos = np.array(m.cam_pos[cam], dtype=float)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.cam_quat[cam])
    forward = -rot.reshape(3, 3)[:, 2]
    if forward[2] >= -1e-6 or pos[2] <= plane_z:
        raise PbsInputError(f"camera {camera!r} of scene {scene!r} does not look down at the table")
    look_at = pos + forward * ((plane_z - pos[2]) / forward[2])
    offset = pos - look_at
    length = float(np.linalg.norm(offset))
    azimuth = np.arctan2(offset[1], offset[0]) + np.radians(yaw)
    elevation = np.arcsin(offset[2] / length) + np.radians(pitch)
    new_pos = look_at + length * distance * np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ]
    )
    z_axis = (new_pos - look_at) / np.linalg.norm(new_pos - look_at)
    x_axis = np.cross(-z_axis, [0.0, 0.0, 1.0])
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.column_stack([x_axis, y_axis, z_axis]).reshape(-1))
    m.cam_pos[cam] = new_pos
    m.cam_quat[cam] = quat
