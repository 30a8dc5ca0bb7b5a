"""The native MuJoCo default scene: "put the red cube in the bowl", beside an orange-red look-alike.

Layout, units and frames are documented in ``pytest_pbs/scenes/README.md``; the MJCF is
``pytest_pbs/scenes/tabletop.xml``, package data read through :mod:`importlib.resources`, so an
installed wheel finds it wherever it lives. World frame: z up, table top at ``z = 0``, metres.

Action (4 floats): ``[x, y, z, grip]`` -- the absolute target of the grasp point (the point
between the fingertips) in the world frame, metres, clipped to the gantry's range, and the
gripper command in ``[-1, 1]`` (``-1`` fully open, ``+1`` fully closed; in between moves the
finger targets linearly). Control runs at 20 Hz (25 physics steps of 2 ms).

State (4 floats, ``float32``): grasp point ``x, y, z`` (metres) and the finger gap (metres,
0 closed .. 0.09 open). Proprioception only: the policy must find the cube in the camera image.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa llvmpipe: no render worker threads. For 84x84 images they cost more than they give
# (1.6 ms vs 2.4 ms per control step on one core); only takes effect before GL starts.
os.environ.setdefault("LP_NUM_THREADS", "0")

import atexit
import importlib.resources
import math
import time
import weakref
from dataclasses import dataclass
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Self

import mujoco
import numpy as np

from pytest_pbs.core.interfaces import Observation, Policy
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.sim import domain_shift as shifting
from pytest_pbs.sim.base import (
    STATE_KEY,
    TASK_KEY,
    PlacementRejected,
    SimulationError,
    check_factor_range,
    image_key,
    orbit_camera,
    top_view_pixels,
)
from pytest_pbs.sim.expert import TabletopExpert
from pytest_pbs.sim.rendering import SharedContextRenderer

__all__ = ["DISTRACTORS", "TabletopLayout", "TabletopScene", "default_scene_path"]

#: Distractor identities (factor ``distractor``): ``name -> (MuJoCo geom type, rgba)``; every
#: one has the target's 4 cm footprint and height, so feasibility does not depend on it.
#: ``orange_cube`` is the MJCF's own look-alike, ``crimson_cube`` a second look-alike (closer
#: to the target's red), ``green_cylinder`` a clearly different object (colour and shape).
DISTRACTORS: dict[str, tuple[str, tuple[float, float, float, float]]] = {
    "orange_cube": ("box", (0.85, 0.25, 0.1, 1.0)),
    "crimson_cube": ("box", (0.7, 0.05, 0.18, 1.0)),
    "green_cylinder": ("cylinder", (0.15, 0.65, 0.2, 1.0)),
}

#: Environment variable naming a folder that holds ``tabletop.xml`` (overrides the default).
SCENES_DIR_ENV = "PBS_SCENES_DIR"


def default_scene_path() -> Traversable:
    """The MJCF of the scene: ``$PBS_SCENES_DIR/tabletop.xml`` if set, else the bundled one.

    The bundled file is package data of :mod:`pytest_pbs` (``pytest_pbs/scenes/tabletop.xml``),
    found through :mod:`importlib.resources` in a source checkout and in an installed wheel alike.
    """
    override = os.environ.get(SCENES_DIR_ENV)
    if override:
        return Path(override) / "tabletop.xml"
    return importlib.resources.files("pytest_pbs").joinpath("scenes", "tabletop.xml")


@dataclass(frozen=True)
class TabletopLayout:
    """Fixed geometry of the tabletop scene (world frame, metres); must match the MJCF.

    Attributes
    ----------
    target_xy : tuple of float
        Nominal centre of the red target cube; each reset jitters it by up to
        ``target_jitter`` along x and y.
    bowl_xy : tuple of float
        Nominal centre of the bowl; jittered by up to ``bowl_jitter``.
    home_xyz : tuple of float
        Nominal start of the grasp point; jittered by up to ``home_jitter``.
    cube_half : float
        Half edge of the target and distractor cubes.
    bowl_outer_half, bowl_inner_half : float
        Half sides of the bowl's outer footprint and of its inner floor.
    base_xy, base_radius : float
        Centre and radius of the robot base column.
    margin : float
        Clearance added to every exclusion zone.
    """

    target_xy: tuple[float, float] = (0.0, -0.12)
    bowl_xy: tuple[float, float] = (0.0, 0.14)
    home_xyz: tuple[float, float, float] = (-0.12, 0.0, 0.20)
    target_jitter: float = 0.06
    bowl_jitter: float = 0.01
    home_jitter: float = 0.02
    cube_half: float = 0.02
    bowl_outer_half: float = 0.063
    bowl_inner_half: float = 0.055
    base_xy: tuple[float, float] = (-0.36, 0.0)
    base_radius: float = 0.06
    margin: float = 0.005


#: Distractor workspace Omega (world frame, metres).
WORKSPACE = Workspace(xmin=-0.26, xmax=0.20, ymin=-0.26, ymax=0.26)

#: Physics steps per control step (timestep 2 ms -> 20 Hz control).
SUBSTEPS = 25
#: Settling time after placing objects, in physics steps (0.1 s).
SETTLE_STEPS = 50
#: How far (metres) a settled distractor may drift before the placement is rejected.
SETTLE_TOLERANCE = 0.003
#: Finger joint travel (metres): 0 closed, this value fully open (per finger).
FINGER_OPEN = 0.045
#: A placement is feasible only if at least this share of the target's jitter square stays
#: clear of it ...
MIN_TARGET_FREE_SHARE = 0.1
#: ... so that this many draws of the target find a clear spot but for odds of 0.9**200.
TARGET_DRAWS = 200
#: Where a removed distractor is parked (on a plate behind the front camera).
PARKING_XY = (2.0, 0.0)


_LIVE_SCENES: weakref.WeakSet[TabletopScene] = weakref.WeakSet()
_EXIT_HOOK: list[bool] = []


def _close_live_scenes() -> None:
    # Free GL contexts while EGL still works (otherwise Renderer.__del__ is noisy at exit).
    for scene in list(_LIVE_SCENES):
        scene.close()


def _new_renderer(model: mujoco.MjModel, height: int, width: int) -> SharedContextRenderer:
    renderer = SharedContextRenderer(model, height, width)
    if not _EXIT_HOOK:
        # mujoco's EGL backend registers eglTerminate at its first context; atexit runs hooks
        # last-in first-out, so ours, registered after it, closes the renderers first.
        atexit.register(_close_live_scenes)
        _EXIT_HOOK.append(True)
    return renderer


class TabletopScene:
    """Native MuJoCo tabletop: pick the red cube and put it in the bowl (see module docstring).

    Parameters
    ----------
    cameras
        Cameras rendered into each observation; ``"front"`` (default) and/or ``"wrist"``.
    image_size
        Side of the square camera images in pixels (84 or 96 are typical).
    horizon
        Default maximum number of control steps per rollout.
    layout
        Scene geometry; the default matches ``pytest_pbs/scenes/tabletop.xml``.
    xml_path
        MJCF file; default :func:`default_scene_path`.
    distractor
        Identity of the distractor, one of :data:`DISTRACTORS` (default the orange look-alike).
    camera_yaw, camera_pitch
        Degrees the front camera is turned about the vertical axis through the table point it
        looks at (positive: towards +y) and raised above its elevation of about 41.8 degrees.
    camera_distance
        Factor on the front camera's distance from that point (1: the MJCF's 0.75 m).
    light
        Factor on the light's diffuse and ambient intensity (1: as in the MJCF).
    domain_shift
        A preset name or a :class:`~pytest_pbs.sim.domain_shift.DomainShift` (default off).

    Notes
    -----
    ``distractor``, ``camera_*`` and ``light`` are the scene's factors
    (``@pytest.mark.pbs(factors={"camera_yaw": (-15, 15, 3)})``): ``pbs_cell.run`` calls the
    scene factory with the item's levels as keyword arguments. At their defaults the model is
    the MJCF's, unchanged.
    """

    name = "tabletop"
    instruction = "put the red cube in the bowl"
    workspace = WORKSPACE
    action_dim = 4
    control_hz = 20.0

    def __init__(
        self,
        cameras: tuple[str, ...] | list[str] = ("front",),
        image_size: int = 84,
        horizon: int = 120,
        layout: TabletopLayout | None = None,
        xml_path: str | os.PathLike[str] | None = None,
        distractor: str = "orange_cube",
        camera_yaw: float = 0.0,
        camera_pitch: float = 0.0,
        camera_distance: float = 1.0,
        light: float = 1.0,
        domain_shift: str | shifting.DomainShift | None = None,
    ) -> None:
        self.layout = layout if layout is not None else TabletopLayout()
        self.horizon = int(horizon)
        self.camera_names = tuple(cameras)
        self.image_size = int(image_size)
        resource = Path(xml_path) if xml_path is not None else default_scene_path()
        if not resource.is_file():
            if xml_path is not None:
                where = "xml_path="
            elif os.environ.get(SCENES_DIR_ENV):
                where = f"${SCENES_DIR_ENV}"
            else:
                where = "the pytest_pbs package data; reinstall pytest-pbs"
            raise PbsInputError(
                f"scene file {resource} not found (from {where}); pass xml_path= or set "
                f"${SCENES_DIR_ENV} to a folder holding tabletop.xml"
            )
        with importlib.resources.as_file(resource) as path:
            self.model, self._action_noise = shifting.build_model(path, domain_shift)
        self.distractor = str(distractor)
        self._apply_factors(float(camera_yaw), float(camera_pitch), float(camera_distance), light)
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)
        for camera in self.camera_names:
            if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
                raise PbsInputError(
                    f"unknown camera {camera!r} for scene 'tabletop'; valid: front, wrist"
                )
        self._renderer: SharedContextRenderer | None = None
        self._top_renderers: dict[int, SharedContextRenderer] = {}
        self.render_time_total = 0.0
        self._seed = 0

        m = self.model
        self._target_qadr = int(m.jnt_qposadr[m.joint("target").id])
        self._target_vadr = int(m.jnt_dofadr[m.joint("target").id])
        self._distractor_qadr = int(m.jnt_qposadr[m.joint("distractor").id])
        self._distractor_vadr = int(m.jnt_dofadr[m.joint("distractor").id])
        self._hand_qadr = [
            int(m.jnt_qposadr[m.joint(n).id]) for n in ("hand_x", "hand_y", "hand_z")
        ]
        self._finger_qadr = [
            int(m.jnt_qposadr[m.joint(n).id]) for n in ("finger_left", "finger_right")
        ]
        self._hand_ctrl_low = m.actuator_ctrlrange[:3, 0].copy()
        self._hand_ctrl_high = m.actuator_ctrlrange[:3, 1].copy()
        self._bowl_mocap = int(m.body_mocapid[m.body("bowl").id])
        self._finger_geoms = {m.geom("finger_left").id, m.geom("finger_right").id}
        self._target_geom = m.geom("target").id
        self._distractor_present = True
        # Derived quantities (body poses) are computed only by a forward pass: without it the
        # top view of a scene that was never reset renders black.
        mujoco.mj_forward(self.model, self.data)
        _LIVE_SCENES.add(self)

    def _apply_factors(self, yaw: float, pitch: float, distance: float, light: float) -> None:
        """Distractor identity, front-camera pose and light, set on the compiled model."""
        m = self.model
        if self.distractor not in DISTRACTORS:
            raise PbsInputError(
                f"unknown distractor {self.distractor!r} for scene 'tabletop'; valid: "
                f"{', '.join(DISTRACTORS)}"
            )
        light = check_factor_range("tabletop", "light", light, 0.0, 3.0)
        geom_type, rgba = DISTRACTORS[self.distractor]
        gid = m.geom("distractor").id
        m.geom_rgba[gid] = rgba
        if geom_type == "cylinder":
            half = self.layout.cube_half
            m.geom_type[gid] = mujoco.mjtGeom.mjGEOM_CYLINDER
            m.geom_size[gid] = [half, half, 0.0]
            m.geom_rbound[gid] = half * math.sqrt(2.0)
        orbit_camera(m, "front", yaw, pitch, distance, 0.0, scene="tabletop")
        if light != 1.0:
            m.light_diffuse[:] = m.light_diffuse * light
            m.vis.headlight.diffuse[:] = np.asarray(m.vis.headlight.diffuse) * light
            m.vis.headlight.ambient[:] = np.asarray(m.vis.headlight.ambient) * light

    # ------------------------------------------------------------------ placement
    def is_feasible(self, x: float, y: float) -> bool:
        """Whether the distractor may be placed at ``(x, y)``.

        Inside the workspace, clear of the bowl (jitter included) and of the robot base, leaves
        the target cube somewhere to stand in its jitter square (a reset draws the cube again
        while it would overlap the distractor), and stays put when settled (0.1 s of physics
        in a scratch state). Deterministic and independent of any seed.
        """
        if not (math.isfinite(x) and math.isfinite(y)) or not self.workspace.contains(x, y):
            return False
        if not self._clear_of_fixtures(x, y):
            return False
        lay = self.layout
        self._place(
            self._scratch,
            target_xy=self._farthest_target_spot(x, y),
            bowl_xy=lay.bowl_xy,
            home=lay.home_xyz,
            distractor_xy=(x, y),
        )
        return self._settle_error(self._scratch, (x, y)) is None

    @property
    def _overlap_reach(self) -> float:
        # Centre distance (per axis) below which the two cubes' footprints overlap.
        return 2 * self.layout.cube_half + self.layout.margin

    def _overlaps_target(self, x: float, y: float, target: tuple[float, float]) -> bool:
        reach = self._overlap_reach
        return abs(x - target[0]) < reach and abs(y - target[1]) < reach

    def _target_free_share(self, x: float, y: float) -> float:
        # Share of the target's jitter square where the cube would not overlap the distractor.
        lay = self.layout
        reach = self._overlap_reach
        j = lay.target_jitter
        if j <= 0:
            return 0.0 if self._overlaps_target(x, y, lay.target_xy) else 1.0
        share = 1.0
        for centre, pos in zip(lay.target_xy, (x, y), strict=True):
            low, high = max(centre - j, pos - reach), min(centre + j, pos + reach)
            share *= max(0.0, high - low) / (2 * j)
        return 1.0 - share

    def _farthest_target_spot(self, x: float, y: float) -> tuple[float, float]:
        # The corner of the target's jitter square farthest from the distractor.
        lay = self.layout
        tx, ty = lay.target_xy
        j = lay.target_jitter
        return (tx - j if x >= tx else tx + j, ty - j if y >= ty else ty + j)

    def _clear_of_fixtures(self, x: float, y: float) -> bool:
        lay = self.layout
        half = lay.cube_half
        if self._target_free_share(x, y) < MIN_TARGET_FREE_SHARE:
            return False
        reach = lay.bowl_outer_half + half + lay.bowl_jitter + lay.margin
        bx, by = lay.bowl_xy
        if abs(x - bx) < reach and abs(y - by) < reach:
            return False
        cx, cy = lay.base_xy
        return math.hypot(x - cx, y - cy) >= lay.base_radius + half * math.sqrt(2) + lay.margin

    def _place(
        self,
        data: mujoco.MjData,
        target_xy: tuple[float, float],
        bowl_xy: tuple[float, float],
        home: tuple[float, float, float],
        distractor_xy: tuple[float, float] | None,
    ) -> None:
        m = self.model
        mujoco.mj_resetData(m, data)
        half = self.layout.cube_half
        z = half + 0.0005
        data.qpos[self._target_qadr : self._target_qadr + 7] = [*target_xy, z, 1, 0, 0, 0]
        dxy = PARKING_XY if distractor_xy is None else distractor_xy
        data.qpos[self._distractor_qadr : self._distractor_qadr + 7] = [*dxy, z, 1, 0, 0, 0]
        data.mocap_pos[self._bowl_mocap] = [*bowl_xy, 0.0]
        for adr, value in zip(self._hand_qadr, home, strict=True):
            data.qpos[adr] = value
        for adr in self._finger_qadr:
            data.qpos[adr] = FINGER_OPEN
        data.ctrl[:3] = home
        data.ctrl[3:5] = FINGER_OPEN
        mujoco.mj_forward(m, data)
        mujoco.mj_step(m, data, nstep=SETTLE_STEPS)

    def _settle_error(self, data: mujoco.MjData, xy: tuple[float, float]) -> str | None:
        pos = data.qpos[self._distractor_qadr : self._distractor_qadr + 3]
        drift = math.hypot(pos[0] - xy[0], pos[1] - xy[1])
        dz = abs(pos[2] - self.layout.cube_half)
        if drift > SETTLE_TOLERANCE or dz > SETTLE_TOLERANCE:
            return (
                f"distractor placed at ({xy[0]:.4f}, {xy[1]:.4f}) did not stay put: "
                f"it moved {drift * 1000:.1f} mm sideways and {dz * 1000:.1f} mm in height "
                "while settling"
            )
        return None

    # ------------------------------------------------------------------ episode
    def reset(self, distractor_xy: tuple[float, float] | None, seed: int) -> Observation:
        """Start an episode with the distractor at ``distractor_xy`` (``None``: removed).

        The seed jitters the target cube (up to ``layout.target_jitter``), the bowl and the
        gripper's start; the distractor goes exactly where asked. Where the target's draw would
        overlap the distractor, the target is drawn again from the same seeded stream (so a
        placement away from the target leaves every draw as it was).

        Raises
        ------
        PlacementRejected
            If the distractor (or the target) moved while settling.
        """
        lay = self.layout
        self._seed = self._action_noise.start_episode(seed)
        rng = np.random.default_rng(self._seed)
        if distractor_xy is not None:
            dx, dy = float(distractor_xy[0]), float(distractor_xy[1])
            if not (math.isfinite(dx) and math.isfinite(dy)):
                raise PbsInputError(f"distractor position {distractor_xy!r} is not finite")
            distractor: tuple[float, float] | None = (dx, dy)
        else:
            distractor = None
        for _ in range(TARGET_DRAWS):
            draw = np.asarray(lay.target_xy) + rng.uniform(-lay.target_jitter, lay.target_jitter, 2)
            target = (float(draw[0]), float(draw[1]))
            if distractor is None or not self._overlaps_target(*distractor, target):
                break
        else:
            raise PlacementRejected(
                f"no place for the target cube beside the distractor at {distractor_xy!r} "
                f"after {TARGET_DRAWS} draws"
            )
        bowl = tuple(np.asarray(lay.bowl_xy) + rng.uniform(-lay.bowl_jitter, lay.bowl_jitter, 2))
        home = tuple(np.asarray(lay.home_xyz) + rng.uniform(-lay.home_jitter, lay.home_jitter, 3))
        self._distractor_present = distractor is not None
        self._place(
            self.data,
            target_xy=target,
            bowl_xy=(float(bowl[0]), float(bowl[1])),
            home=(float(home[0]), float(home[1]), float(home[2])),
            distractor_xy=distractor,
        )
        if distractor is not None:
            problem = self._settle_error(self.data, distractor)
            if problem is not None:
                raise PlacementRejected(problem)
        tpos = self.data.qpos[self._target_qadr : self._target_qadr + 2]
        if math.hypot(tpos[0] - target[0], tpos[1] - target[1]) > SETTLE_TOLERANCE:
            raise PlacementRejected(
                f"target cube was pushed while settling (distractor at {distractor_xy!r})"
            )
        self.data.time = 0.0
        return self._observation()

    def step(self, action: np.ndarray) -> tuple[Observation, bool]:
        """Apply ``[x, y, z, grip]`` for one control step (50 ms); see the module docstring.

        Returns
        -------
        observation, done
            ``done`` is true once the task succeeded or the target cube fell off the table.

        Raises
        ------
        PbsInputError
            If the action has the wrong shape.
        SimulationError
            If the action is not finite or the physics became unstable.
        """
        return self._step(action, images=True)

    def step_without_images(self, action: np.ndarray) -> tuple[Observation, bool]:
        """:meth:`step`, with an observation that holds no camera images (state and task only).

        The physics is exactly :meth:`step`'s (rendering reads the state, never writes it); the
        rollout runner calls this for the steps whose observation the policy will not read
        (a chunking policy reads one observation per chunk), so those frames are never drawn.
        """
        return self._step(action, images=False)

    def _step(self, action: np.ndarray, images: bool) -> tuple[Observation, bool]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,):
            raise PbsInputError(f"tabletop expects a 4-d action [x, y, z, grip], got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise SimulationError(f"non-finite action {a.tolist()}")
        d = self.data
        d.ctrl[:3] = self._action_noise.apply(a[:3], self._hand_ctrl_low, self._hand_ctrl_high)
        grip = min(max(a[3], -1.0), 1.0)
        d.ctrl[3:5] = FINGER_OPEN * (1.0 - grip) / 2.0
        mujoco.mj_step(self.model, d, nstep=SUBSTEPS)
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0 or not np.all(
            np.isfinite(d.qpos)
        ):
            raise SimulationError("physics became unstable (non-finite state)")
        obs = self._observation(images)
        tz = d.qpos[self._target_qadr + 2]
        done = self.success() or tz < -0.05
        return obs, bool(done)

    def success(self) -> bool:
        """Red cube resting inside the bowl's footprint, released (no finger touching it)."""
        d = self.data
        pos = d.qpos[self._target_qadr : self._target_qadr + 3]
        bowl = d.mocap_pos[self._bowl_mocap]
        limit = self.layout.bowl_inner_half - 0.01
        if abs(pos[0] - bowl[0]) > limit or abs(pos[1] - bowl[1]) > limit:
            return False
        if pos[2] > 0.008 + 2 * self.layout.cube_half:
            return False
        if np.linalg.norm(d.qvel[self._target_vadr : self._target_vadr + 3]) > 0.05:
            return False
        for i in range(d.ncon):
            c = d.contact[i]
            pair = (int(c.geom1), int(c.geom2))
            if self._target_geom in pair and (
                pair[0] in self._finger_geoms or pair[1] in self._finger_geoms
            ):
                return False
        return True

    # ------------------------------------------------------------------ observations
    def _state(self) -> np.ndarray:
        q = self.data.qpos
        gap = q[self._finger_qadr[0]] + q[self._finger_qadr[1]]
        return np.array(
            [q[self._hand_qadr[0]], q[self._hand_qadr[1]], q[self._hand_qadr[2]], gap],
            dtype=np.float32,
        )

    def _observation(self, images: bool = True) -> Observation:
        obs: Observation = {STATE_KEY: self._state(), TASK_KEY: self.instruction}
        if images and self.camera_names:
            t0 = time.perf_counter()
            if self._renderer is None:
                self._renderer = _new_renderer(self.model, self.image_size, self.image_size)
            for camera in self.camera_names:
                self._renderer.update_scene(self.data, camera=camera)
                obs[image_key(camera)] = self._renderer.render()
            self.render_time_total += time.perf_counter() - t0
        return obs

    def top_view(self, size: int = 512) -> np.ndarray:
        """Orthographic image from straight above, ``size x size x 3`` ``uint8``.

        Image right is +x, image up is +y; covers :meth:`top_view_extent` (the whole table).
        """
        size = int(size)
        if not 1 <= size <= 1024:
            raise PbsInputError(f"top view size must be in 1..1024 pixels, got {size}")
        renderer = self._top_renderers.get(size)
        if renderer is None:
            renderer = _new_renderer(self.model, size, size)
            self._top_renderers[size] = renderer
        renderer.update_scene(self.data, camera="top")
        return renderer.render()

    def top_view_extent(self) -> tuple[float, float, float, float]:
        """World rectangle ``(xmin, xmax, ymin, ymax)`` the top view covers."""
        cam = self.model.camera("top")
        half = float(self.model.cam_fovy[cam.id]) / 2.0
        cx, cy = float(self.model.cam_pos[cam.id][0]), float(self.model.cam_pos[cam.id][1])
        return (cx - half, cx + half, cy - half, cy + half)

    def world_to_top_view_pixels(self, x: float, y: float, size: int = 512) -> tuple[float, float]:
        """Pixel ``(column, row)`` of world point ``(x, y)`` in :meth:`top_view` of ``size``."""
        return top_view_pixels(self.top_view_extent(), x, y, size)

    # ------------------------------------------------------------------ privileged state
    def target_position(self) -> np.ndarray:
        """True world position of the target cube's centre (privileged; for the expert)."""
        return self.data.qpos[self._target_qadr : self._target_qadr + 3].copy()

    def distractor_position(self) -> np.ndarray | None:
        """True world position of the distractor, ``None`` if removed (for tests, not experts)."""
        if not self._distractor_present:
            return None
        return self.data.qpos[self._distractor_qadr : self._distractor_qadr + 3].copy()

    def bowl_position(self) -> np.ndarray:
        """World position of the bowl's centre at table height (privileged; for the expert)."""
        return self.data.mocap_pos[self._bowl_mocap].copy()

    def physics_state(self) -> np.ndarray:
        """Full physics state (time, qpos, qvel, act) as one array, for determinism checks."""
        d = self.data
        return np.concatenate([[d.time], d.qpos, d.qvel, d.act])

    def expert(self) -> Policy:
        """A fresh scripted expert (reads the true cube position, never the distractor's)."""
        return TabletopExpert(self)

    def close(self) -> None:
        """Release the renderers (and the shared GL context with the process's last one)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        for renderer in self._top_renderers.values():
            renderer.close()
        self._top_renderers.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
