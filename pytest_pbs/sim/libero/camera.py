"""Images of a LIBERO scene: the top view through robosuite's offscreen context, the state's
orientation as openpi's LIBERO client computes it."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pytest_pbs.errors import PbsInputError

__all__ = ["TOP_EXTENT", "quat_to_axis_angle", "render_top_view", "top_view_extent"]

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


def render_top_view(sim: Any, extent: Rect, table_top: float, size: int) -> np.ndarray:
    """Orthographic ``size x size`` view from above of ``extent`` (image right = +x, up = +y).

    Renders through robosuite's own offscreen context (``sim._render_context_offscreen``) and
    its free camera, and restores the camera and the model's visual settings afterwards.

    Raises
    ------
    PbsInputError
        If ``size`` is outside 1..2048 or the scene has no offscreen context (no camera).
    """
    size = int(size)
    if not 1 <= size <= 2048:
        raise PbsInputError(f"top view size must be in 1..2048 pixels, got {size}")
    context = sim._render_context_offscreen
    if context is None:
        raise PbsInputError("the LIBERO scene renders a top view only with a camera enabled")
    model = sim.model._model
    cam = context.cam
    saved = (cam.type, cam.fixedcamid, float(model.vis.global_.fovy))
    saved_ortho = int(model.vis.global_.orthographic)
    xmin, xmax, ymin, ymax = extent
    cam.lookat[:] = [(xmin + xmax) / 2, (ymin + ymax) / 2, table_top]
    cam.distance = 2.0
    cam.elevation = -90.0
    cam.azimuth = 90.0
    model.vis.global_.orthographic = 1
    model.vis.global_.fovy = xmax - xmin
    try:
        context.render(width=size, height=size, camera_id=-1)
        image = context.read_pixels(size, size, depth=False)
    finally:
        model.vis.global_.orthographic = saved_ortho
        model.vis.global_.fovy = saved[2]
        cam.type = saved[0]
        cam.fixedcamid = saved[1]
    return np.ascontiguousarray(np.asarray(image, dtype=np.uint8)[::-1])
