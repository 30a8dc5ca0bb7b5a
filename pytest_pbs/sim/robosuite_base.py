"""What the robosuite-backed scenes share: the step, the observation, the model access.

:class:`~pytest_pbs.sim.robosuite_lift.RobosuiteLiftScene` (robosuite 1.5.1, main venv) and
:class:`~pytest_pbs.sim.libero.LiberoScene` (robosuite 1.4.0, LIBERO's venv) both drive a
Panda through robosuite's OSC_POSE controller with 7-d delta actions at 20 Hz and read the same
raw observation keys. This module imports neither robosuite nor mujoco, so it serves both venvs.

A subclass sets :attr:`env` (whose ``step`` returns robosuite's ``(obs, reward, done, info)``),
:attr:`_sim` (robosuite's ``MjSim``), :attr:`_robosuite_env` (the robosuite environment
itself), :attr:`camera_names`, :attr:`instruction`, :attr:`_raw` (the last raw observation),
implements :meth:`_state` and :meth:`success`, and calls :meth:`_gate_cameras` once the
environment exists.

Reproducibility. robosuite and LIBERO draw from numpy's *global* generator (object and fixture
placements, the arm's initial joint noise), which numpy seeds from the operating system in
every process; and the Panda gripper integrates its command in a Python attribute
(``current_action``) that no reset clears, so an episode's first steps depended on how the
previous episode in that process ended. :func:`seeded_global_rng` and :func:`reset_grippers`
are what the scenes use against both.

One GL context per scene. robosuite's offscreen context makes itself current when it is
created and never again, so in a process holding two scenes (a camera-less copy for placement
checks, the copy a checkpoint is checked against) the older scene rendered through whichever
context was made last, or one already freed: mostly the right image, with a few pixels off.
Every render here makes the scene's own context current first (:func:`make_context_current`).
Freeing had the mirror-image fault: robosuite frees a context's textures and buffers in
whichever context is current, i.e. a scene that is closed, or collected unclosed, deleted
another scene's textures; :func:`guard_context_frees` makes the dying context current first.
And robosuite's context grows its framebuffer (a new context) when asked for a larger image
than it holds, which a 512 px top view did; llvmpipe's pixels depend on the framebuffer's size,
so every camera frame after the first top view differed slightly. Top views are drawn by a
renderer of their own (:meth:`_render_top`); the camera frames keep robosuite's framebuffer.

Frames nobody looks at. robosuite renders every camera at every control step (and twice more
in a reset). The camera sensors are gated (:meth:`_gate_cameras`): when the gate is closed the
sensor returns a blank frame instead of rendering. robosuite's sampling clock runs exactly as
before, so the frames that are rendered are the ones robosuite would have rendered at that
instant, and the physics never reads them.
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from pytest_pbs.core.interfaces import STATE_KEY, TASK_KEY, Observation, SimulationError, image_key
from pytest_pbs.errors import PbsInputError

__all__ = [
    "RobosuiteSceneBase",
    "guard_context_frees",
    "make_context_current",
    "reset_grippers",
    "reset_with_retries",
    "seeded_global_rng",
]


def guard_context_frees(sim: Any) -> None:
    """Make robosuite free every offscreen render context in that context (once per class).

    robosuite's ``MjRenderContext.__del__`` frees the MuJoCo render context (textures, frame
    buffers) before it destroys its GL context, without making it current: the objects of
    whichever scene rendered last were deleted instead. Wrapped, it makes its own context
    current first; what it frees is then its own.
    """
    context = getattr(sim, "_render_context_offscreen", None)
    if context is None:
        return
    owner = next(k for k in type(context).__mro__ if "__del__" in vars(k))
    original = vars(owner)["__del__"]
    if getattr(original, "_pbs_guarded", False):
        return

    def free_in_own_context(self: Any) -> None:
        gl_ctx = getattr(self, "gl_ctx", None)
        if gl_ctx is not None and getattr(gl_ctx, "_context", None):
            with contextlib.suppress(Exception):
                gl_ctx.make_current()
        original(self)

    free_in_own_context._pbs_guarded = True  # type: ignore[attr-defined]
    owner.__del__ = free_in_own_context  # type: ignore[attr-defined]


def make_context_current(sim: Any) -> None:
    """Make the GL context of ``sim``'s offscreen renderer current (if it has one)."""
    context = getattr(sim, "_render_context_offscreen", None)
    if context is not None:
        context.gl_ctx.make_current()


@contextlib.contextmanager
def seeded_global_rng(seed: int) -> Iterator[None]:
    """Seed numpy's global generator from ``seed`` for the block, then restore the caller's.

    robosuite and LIBERO sample placements and joint noise from the global generator; inside
    this block their draws are a function of ``seed``, and the caller's stream is untouched.
    """
    saved = np.random.get_state()  # noqa: NPY002 (robosuite samples from the global RNG)
    np.random.seed(np.random.SeedSequence(int(seed)).generate_state(4))  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(saved)  # noqa: NPY002


def reset_with_retries(env: Any, tries: int) -> None:
    """robosuite's ``env.reset()``, retried up to ``tries`` times where a placement draw fails
    (``RandomizationError``), as LIBERO's own ``ControlEnv.reset`` does; unlike that loop,
    which swallows every exception and then spins forever, any other error is raised."""
    from robosuite.utils.errors import RandomizationError

    for _ in range(tries - 1):
        try:
            env.reset()
            return
        except RandomizationError:
            continue
    env.reset()


def reset_grippers(env: Any) -> None:
    """Put every gripper's integrated command back to a fresh environment's (zeros).

    robosuite's Panda gripper adds ``speed * sign(command)`` to ``current_action`` at every
    simulation substep and never resets it, so without this an episode would start with the
    fingers closing or opening as the previous episode left them.
    """
    for robot in getattr(env, "robots", ()):
        grippers = robot.gripper
        for gripper in grippers.values() if isinstance(grippers, dict) else [grippers]:
            if hasattr(gripper, "current_action"):
                gripper.current_action = np.zeros(gripper.dof)


class RobosuiteSceneBase:
    """Shared members of the robosuite scenes (not a scene on its own).

    Notes
    -----
    The cameras' images are turned upright (row 0 at the top; robosuite renders bottom-up).
    """

    name = "robosuite"
    #: How the scene is named in errors about its actions.
    action_label = "robosuite"
    action_dim = 7
    control_hz = 20.0
    env: Any
    instruction: str
    camera_names: tuple[str, ...]
    _raw: dict[str, Any]
    #: Seconds spent rendering camera frames, since the scene was built.
    render_time_total: float = 0.0
    _images_on: bool = True
    #: Largest top view (pixels).
    TOP_VIEW_MAX = 2048

    # ------------------------------------------------------------------ model access
    @property
    def _sim(self) -> Any:
        """robosuite's ``MjSim`` of the environment."""
        raise NotImplementedError

    @property
    def _robosuite_env(self) -> Any:
        """The robosuite environment (its observables, robots and ``sim``)."""
        raise NotImplementedError

    @property
    def _model(self) -> Any:
        return self._sim.model._model

    @property
    def _data(self) -> Any:
        return self._sim.data._data

    def _disable_costly_rendering(self) -> None:
        """Shadows, reflections and multisampling off (3x faster offscreen rendering on CPU)."""
        m = self._model
        m.vis.quality.shadowsize = 0
        m.vis.quality.offsamples = 0
        m.mat_reflectance[:] = 0
        m.light_castshadow[:] = 0

    def _gate_cameras(self) -> None:
        """Wrap each camera's RGB sensor: it renders while :attr:`_images_on`, else it returns
        a blank frame (and counts the rendering time in :attr:`render_time_total`)."""
        self.render_time_total = 0.0
        self._images_on = True
        guard_context_frees(self._sim)
        observables = self._robosuite_env._observables
        for camera in self.camera_names:
            observable = observables[f"{camera}_image"]
            observable._sensor = self._gated(observable._sensor)

    def _gated(self, render: Callable[[Any], Any]) -> Callable[[Any], Any]:
        blank: list[Any] = []

        @functools.wraps(render)  # keeps robosuite's ``__modality__`` tag
        def sensor(obs_cache: Any) -> Any:
            if not self._images_on and blank:
                return blank[0]
            t0 = time.perf_counter()
            make_context_current(self._sim)
            image = render(obs_cache)
            self.render_time_total += time.perf_counter() - t0
            if not blank:
                blank.append(np.zeros_like(image))
            return image

        return sensor

    @contextlib.contextmanager
    def _no_images(self) -> Iterator[None]:
        """Camera sensors return blank frames inside the block (nothing is rendered)."""
        self._images_on = False
        try:
            yield
        finally:
            self._images_on = True

    def _render_top(self, size: int, camera: Any) -> np.ndarray:
        """``size x size`` image (row 0 at the top) from ``camera`` (a camera name or a
        ``mujoco.MjvCamera``), drawn by a renderer of its own, never robosuite's.

        Raises
        ------
        PbsInputError
            If ``size`` is outside 1..:attr:`TOP_VIEW_MAX`.
        """
        import mujoco

        size = int(size)
        if not 1 <= size <= self.TOP_VIEW_MAX:
            raise PbsInputError(
                f"top view size must be in 1..{self.TOP_VIEW_MAX} pixels, got {size}"
            )
        renderers: dict[int, Any] = self.__dict__.setdefault("_top_renderers", {})
        renderer = renderers.get(size)
        if renderer is None:
            vis = self._model.vis.global_  # robosuite's own context keeps the size it has
            vis.offwidth, vis.offheight = max(vis.offwidth, size), max(vis.offheight, size)
            renderer = mujoco.Renderer(self._model, size, size)
            renderers[size] = renderer
        renderer.update_scene(self._data, camera=camera)
        return np.ascontiguousarray(renderer.render())

    def _close_top_renderers(self) -> None:
        for renderer in self.__dict__.pop("_top_renderers", {}).values():
            renderer.close()

    # ------------------------------------------------------------------ episode
    def step(self, action: np.ndarray) -> tuple[Observation, bool]:
        """Apply a 7-d OSC_POSE action for one control step; ``done`` at the task's success.

        Raises
        ------
        PbsInputError
            If the action is not 7-d.
        SimulationError
            If the action or the resulting physics state is not finite.
        """
        self._advance(action)
        return self._observation(), self.success()

    def step_without_images(self, action: np.ndarray) -> tuple[Observation, bool]:
        """:meth:`step`, with an observation that holds no camera images (state and task only).

        Nothing is rendered; the physics and robosuite's sampling clock are exactly
        :meth:`step`'s. The rollout runner calls this for the steps whose observation the
        policy will not read (a chunking policy reads one observation per chunk).
        """
        with self._no_images():
            self._advance(action)
        return self._observation(images=False), self.success()

    def _advance(self, action: np.ndarray) -> None:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise PbsInputError(f"{self.action_label} expects a 7-d action, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise SimulationError(f"non-finite action {a.tolist()}")
        self._raw, _reward, _done, _info = self.env.step(np.clip(a, -1.0, 1.0))
        if not np.all(np.isfinite(self._data.qpos)):
            raise SimulationError("physics became unstable (non-finite state)")

    def success(self) -> bool:
        """The task's own success check."""
        raise NotImplementedError

    def _state(self, raw: dict[str, Any]) -> np.ndarray:
        """The proprioceptive state vector from robosuite's raw observation."""
        raise NotImplementedError

    def _observation(self, images: bool = True) -> Observation:
        raw = self._raw
        obs: Observation = {
            STATE_KEY: self._state(raw).astype(np.float32),
            TASK_KEY: self.instruction,
        }
        for camera in self.camera_names if images else ():
            obs[image_key(camera)] = np.ascontiguousarray(raw[f"{camera}_image"][::-1])
        return obs

    # ------------------------------------------------------------------ privileged state
    def physics_state(self) -> np.ndarray:
        """qpos and qvel as one array, for determinism checks."""
        d = self._data
        return np.concatenate([d.qpos, d.qvel])
