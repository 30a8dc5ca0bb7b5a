"""Images of a LIBERO scene: the top view's camera, the state's orientation as openpi's LIBERO
client computes it."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import numpy as np

__all__ = ["TOP_EXTENT", "orthographic", "quat_to_axis_angle", "top_view_camera", "top_view_extent"]

#: Side of the square covered by the top view (metres).
TOP_EXTENT = 1.3

#: World rectangle ``(xmin, xmax, ymin, ymax)`` (metres).
Rect = tuple[float, float, float, float]


def quat_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """Axis-angle vector of an ``xyzw`` quaternion (as openpi's LIBERO client computes it)."""
    q = np.asarray(quat, dtype=np.float64).copy()
    q[3] = min(max(q[3], -1.0), 1.0)
    den = math.sqrt(1.0 - q[3] * q[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(q[3]) / den


def top_view_extent(table_rect: Rect) -> Rect:
    """World square ``(xmin, xmax, ymin, ymax)`` of side :data:`TOP_EXTENT` around the table."""
    txmin, txmax, tymin, tymax = table_rect
    cx, cy = (txmin + txmax) / 2, (tymin + tymax) / 2
    half = TOP_EXTENT / 2
    return (cx - half, cx + half, cy - half, cy + half)


def top_view_camera(extent: Rect, table_top: float) -> Any:
    """A free ``mujoco.MjvCamera`` looking straight down at the middle of ``extent``
    (image right = +x, image up = +y); render it with the model orthographic and
    ``fovy`` = the extent's width (:func:`orthographic`)."""
    import mujoco

    xmin, xmax, ymin, ymax = extent
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = [(xmin + xmax) / 2, (ymin + ymax) / 2, table_top]
    cam.distance = 2.0
    cam.elevation = -90.0
    cam.azimuth = 90.0
    return cam


@contextlib.contextmanager
def orthographic(model: Any, fovy: float) -> Iterator[None]:
    """Within the block the model renders orthographically with ``fovy`` (metres); its
    visual settings are restored afterwards."""
    vis = model.vis.global_
    saved = (int(vis.orthographic), float(vis.fovy))
    vis.orthographic, vis.fovy = 1, float(fovy)
    try:
        yield
    finally:
        vis.orthographic, vis.fovy = saved
