"""MuJoCo offscreen renderers that share one OpenGL context per thread and image size.

``mujoco.Renderer`` makes an OpenGL context of its own for every renderer. A worker stepping
B scenes in lockstep then holds B contexts and switches between them for every frame it draws;
sixteen workers on one GPU hold 16 B contexts, among which the driver time-slices the GPU.
A :class:`SharedContextRenderer` draws the same pictures (the same MuJoCo calls: ``MjvScene``,
``MjrContext``, ``mjr_render``, ``mjr_readPixels`` into MuJoCo's offscreen framebuffer) with one
context for every renderer of its thread and image size; each renderer keeps its own
``MjrContext`` (the model's meshes and textures, its own framebuffer) inside it, selected
before each frame.

The images are byte-identical to ``mujoco.Renderer``'s (a test compares them). On this
project's 2-core machine (Mesa llvmpipe) a 64 x 64 frame costs 0.30 ms instead of 0.54 ms
when eight scenes take turns.

A renderer renders in the thread that made it (OpenGL contexts are current in one thread at a
time); the context is freed when the last renderer using it is closed.
"""

from __future__ import annotations

import contextlib
import threading
from typing import Any

import mujoco
import numpy as np
from mujoco import gl_context

__all__ = ["SharedContextRenderer"]

_OFFSCREEN = mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value


class _SharedContext:
    """One OpenGL context and the number of renderers using it."""

    def __init__(self, width: int, height: int) -> None:
        from pytest_pbs.sim import preload_llvm_users

        preload_llvm_users()  # before this process's first GL context (see its docstring)
        factory = gl_context.GLContext
        self.gl: Any = factory(width, height) if factory is not None else None
        self.users = 0

    def make_current(self) -> None:
        if self.gl is not None:
            self.gl.make_current()

    def free(self) -> None:
        if self.gl is not None:
            self.gl.free()
            self.gl = None


_CONTEXTS: dict[tuple[int, int, int], _SharedContext] = {}
_LOCK = threading.Lock()


def _acquire(width: int, height: int) -> tuple[tuple[int, int, int], _SharedContext]:
    key = (threading.get_ident(), width, height)
    with _LOCK:
        context = _CONTEXTS.get(key)
        if context is None:
            context = _CONTEXTS[key] = _SharedContext(width, height)
        context.users += 1
    return key, context


def _release(key: tuple[int, int, int], context: _SharedContext) -> None:
    with _LOCK:
        context.users -= 1
        if context.users > 0:
            return
        if _CONTEXTS.get(key) is context:
            del _CONTEXTS[key]
    context.free()


class SharedContextRenderer:
    """Render a model's scenes to ``height x width x 3`` ``uint8`` images (as
    ``mujoco.Renderer``, whose ``update_scene`` / ``render`` / ``close`` it keeps).

    Parameters
    ----------
    model
        The model whose ``MjData`` it will render.
    height, width
        Image size in pixels (at most the model's offscreen buffer,
        ``<visual><global offwidth offheight>``).
    max_geom
        Most geoms one frame can hold.

    Raises
    ------
    ValueError
        If the image is larger than the model's offscreen buffer.
    """

    def __init__(
        self, model: mujoco.MjModel, height: int, width: int, *, max_geom: int = 10000
    ) -> None:
        buffer_width, buffer_height = model.vis.global_.offwidth, model.vis.global_.offheight
        if width > buffer_width or height > buffer_height:
            raise ValueError(
                f"image {width}x{height} is larger than the model's offscreen buffer "
                f"{buffer_width}x{buffer_height}: raise <visual><global offwidth=... "
                "offheight=...> in the model XML or ask for a smaller image"
            )
        self._model = model
        self._height, self._width = int(height), int(width)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, self._width, self._height)
        self._key, self._context = _acquire(self._width, self._height)
        try:
            self._context.make_current()
            self._mjr: Any = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
            mujoco.mjr_setBuffer(_OFFSCREEN, self._mjr)
        except BaseException:
            _release(self._key, self._context)
            raise

    def update_scene(self, data: mujoco.MjData, camera: str | int = -1) -> None:
        """Update the geometry to draw from ``data``, seen from camera ``camera`` (a name, an
        id, or -1 for the free camera)."""
        model = self._model
        camera_id = camera
        if isinstance(camera, str):
            camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
            if camera_id == -1:
                raise ValueError(f'The camera "{camera}" does not exist.')
        if not -1 <= int(camera_id) < model.ncam:
            raise ValueError(f"The camera id {camera_id} is out of range [-1, {model.ncam}).")
        view = mujoco.MjvCamera()
        view.fixedcamid = int(camera_id)
        if camera_id == -1:
            view.type = mujoco.mjtCamera.mjCAMERA_FREE
            mujoco.mjv_defaultFreeCamera(model, view)
        else:
            view.type = mujoco.mjtCamera.mjCAMERA_FIXED
        mujoco.mjv_updateScene(
            model, data, self._option, None, view, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene
        )

    def render(self) -> np.ndarray:
        """The frame of the last :meth:`update_scene`, ``height x width x 3`` ``uint8``.

        Raises
        ------
        RuntimeError
            After :meth:`close`.
        """
        if self._mjr is None:
            raise RuntimeError("render cannot be called after close.")
        self._context.make_current()
        # the context holds several renderers' framebuffers: bind this one's
        mujoco.mjr_setBuffer(_OFFSCREEN, self._mjr)
        out = np.empty((self._height, self._width, 3), dtype=np.uint8)
        mujoco.mjr_render(self._rect, self._scene, self._mjr)
        mujoco.mjr_readPixels(out, None, self._rect, self._mjr)
        if self._context.gl is not None:  # OpenGL's rows run bottom-up
            out[:] = np.flipud(out)
        return out

    def close(self) -> None:
        """Free this renderer's MuJoCo context; the shared OpenGL context goes with the last."""
        if self._mjr is None:
            return
        self._context.make_current()
        self._mjr.free()
        self._mjr = None
        _release(self._key, self._context)

    def __del__(self) -> None:
        if getattr(self, "_mjr", None) is not None:
            # never closed: free it now (at interpreter exit GL may already be gone)
            with contextlib.suppress(Exception):
                self.close()
