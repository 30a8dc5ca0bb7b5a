"""MuJoCo offscreen renderers that share one OpenGL context per thread and image size.

``mujoco.Renderer`` makes an OpenGL context of its own for every renderer. A worker stepping
B scenes in lockstep then holds B contexts and switches between them for every frame it draws;
sixteen workers on one GPU hold 16 B contexts, among which the driver time-slices the GPU.
A :class:`SharedContextRenderer` draws the same pictures (the same MuJoCo calls: ``MjvScene``,
``MjrContext``, ``mjr_render``, ``mjr_readPixels`` into MuJoCo's offscreen framebuffer) with one
context for every renderer of its thread and image size. Inside it, renderers of the same
model (byte for byte, as ``mj_saveModel`` writes it: the B scenes of one factory) share one
``MjrContext`` (the model's meshes, textures and offscreen framebuffer), selected before each
frame; a renderer reads its frame back before the next one draws.

The images are byte-identical to ``mujoco.Renderer``'s (a test compares them). On this
project's 2-core machine (Mesa llvmpipe) a 64 x 64 frame costs 0.30 ms instead of 0.54 ms
when eight scenes take turns.

A renderer also sizes its geom buffer (``MjvScene``) to the model (1,000 geoms for the
tabletop, :func:`initial_max_geom`) instead of ``mujoco.Renderer``'s fixed 10,000: of the 25 ms
a tabletop renderer took to make, that allocation was 17 ms and its ``MjrContext`` 7 ms. A
frame that uses more than half of it is drawn again in a buffer four times larger, so no geom
is ever left out.

A renderer renders in the thread that made it (OpenGL contexts are current in one thread at a
time); the context is freed when the last renderer using it is closed.
"""

from __future__ import annotations

import contextlib
import hashlib
import threading
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from mujoco import gl_context

__all__ = ["MAX_GEOM", "SharedContextRenderer", "initial_max_geom", "model_fingerprint"]

_OFFSCREEN = mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value
#: ``mujoco.Renderer``'s geom buffer, the most a renderer grows its own to.
MAX_GEOM = 10000


def initial_max_geom(model: mujoco.MjModel) -> int:
    """A geom buffer size for ``model``: 1,000, or four per element it may draw when more.

    ``mjv_updateScene`` draws, with the default visual options, a geom per geom, site,
    rangefinder sensor and tendon wrap, and a few per skin and flex. A frame that uses more
    than half the buffer is drawn again in one four times larger
    (:meth:`SharedContextRenderer.update_scene`); only one that fills it makes MuJoCo warn,
    as ``mujoco.Renderer`` would at its own limit.
    """
    parts = (
        model.ngeom + model.nsite + model.nsensor + model.nwrap + model.ntendon
        + model.nflex + model.nskin
    )  # fmt: skip
    return int(min(MAX_GEOM, max(1000, 4 * parts)))


def model_fingerprint(model: mujoco.MjModel) -> bytes:
    """A digest of everything in ``model`` (its ``mj_saveModel`` bytes): equal for models
    compiled from the same description, different when any field differs."""
    buffer = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return hashlib.blake2b(buffer.tobytes(), digest_size=16).digest()


@dataclass
class _ModelContext:
    """One model's ``MjrContext`` inside a shared OpenGL context, and its renderers' count."""

    mjr: Any
    users: int = 0


class _SharedContext:
    """One OpenGL context, the number of renderers using it, and their ``MjrContext`` by model.

    One thread uses it (the key of :data:`_CONTEXTS` holds the thread), so its ``MjrContext``
    table needs no lock.
    """

    def __init__(self, width: int, height: int) -> None:
        from pytest_pbs.sim import preload_llvm_users

        preload_llvm_users()  # before this process's first GL context (see its docstring)
        factory = gl_context.GLContext
        self.gl: Any = factory(width, height) if factory is not None else None
        self.users = 0
        self._mjr: dict[bytes, _ModelContext] = {}  # by model_fingerprint

    def mjr_context(self, model: mujoco.MjModel, fingerprint: bytes) -> Any:
        """The ``MjrContext`` of ``model`` in this context (made on first use); current here."""
        entry = self._mjr.get(fingerprint)
        if entry is None:
            made = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
            entry = self._mjr[fingerprint] = _ModelContext(made)
        entry.users += 1
        return entry.mjr

    def release_mjr(self, fingerprint: bytes) -> None:
        """One renderer less on ``fingerprint``'s ``MjrContext``: freed with the last one."""
        entry = self._mjr.get(fingerprint)
        if entry is None:
            return
        entry.users -= 1
        if entry.users <= 0:
            del self._mjr[fingerprint]
            entry.mjr.free()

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
        Most geoms the first frame can hold (default :func:`initial_max_geom`); the buffer
        grows, up to :data:`MAX_GEOM`, when a frame fills it.

    Raises
    ------
    ValueError
        If the image is larger than the model's offscreen buffer.
    """

    def __init__(
        self, model: mujoco.MjModel, height: int, width: int, *, max_geom: int | None = None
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
        size = initial_max_geom(model) if max_geom is None else int(max_geom)
        self._scene = mujoco.MjvScene(model, maxgeom=size)
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, self._width, self._height)
        self._fingerprint = model_fingerprint(model)
        self._key, self._context = _acquire(self._width, self._height)
        try:
            self._context.make_current()
            self._mjr: Any = self._context.mjr_context(model, self._fingerprint)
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
        while True:
            mujoco.mjv_updateScene(
                model, data, self._option, None, view, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene
            )
            # more than half full: grow before a frame needs more than there is (a full
            # buffer may have left geoms out), and draw this frame again in the larger one
            size = self._scene.maxgeom
            if 2 * self._scene.ngeom <= size or size >= MAX_GEOM:
                return
            self._scene = mujoco.MjvScene(model, maxgeom=min(MAX_GEOM, 4 * size))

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
        # the context may hold other models' MjrContexts: bind this renderer's framebuffer
        mujoco.mjr_setBuffer(_OFFSCREEN, self._mjr)
        out = np.empty((self._height, self._width, 3), dtype=np.uint8)
        mujoco.mjr_render(self._rect, self._scene, self._mjr)
        mujoco.mjr_readPixels(out, None, self._rect, self._mjr)
        if self._context.gl is not None:  # OpenGL's rows run bottom-up
            out[:] = np.flipud(out)
        return out

    def close(self) -> None:
        """Let go of the shared contexts: its model's ``MjrContext`` and the OpenGL context are
        freed with the last renderer using them."""
        if self._mjr is None:
            return
        self._context.make_current()
        self._context.release_mjr(self._fingerprint)
        self._mjr = None
        _release(self._key, self._context)

    def __del__(self) -> None:
        if getattr(self, "_mjr", None) is not None:
            # never closed: free it now (at interpreter exit GL may already be gone)
            with contextlib.suppress(Exception):
                self.close()
