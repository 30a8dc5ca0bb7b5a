"""robosuite backend: Lift (Panda, OSC_POSE) with a green look-alike distractor cube.

World frame is robosuite's: z up, metres; the table top is at ``z = 0.8`` and centred at
``(0, 0)``; the robot base sits at about ``x = -0.56``.

Action (7 floats, robosuite's default Panda controller, OSC_POSE with delta input):
``[dx, dy, dz, dax, day, daz, grip]`` in ``[-1, 1]``; position deltas scale to at most 5 cm and
rotation deltas to 0.5 rad per control step; ``grip`` -1 opens, +1 closes. Control at 20 Hz.

State (9 floats, ``float32``): end-effector position (3), quaternion ``xyzw`` (4), finger joint
positions (2). Camera: ``agentview`` (upright, ``uint8``).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math
import xml.etree.ElementTree as ET
from typing import Any

import mujoco
import numpy as np
from robosuite.environments.manipulation.lift import Lift
from robosuite.models.objects import BoxObject

from pytest_pbs.core.interfaces import Observation, Policy
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.sim.base import STATE_KEY, PlacementRejected, top_view_pixels
from pytest_pbs.sim.robosuite_base import RobosuiteSceneBase, reset_grippers, seeded_global_rng

__all__ = ["LiftExpert", "RobosuiteLiftScene"]

TABLE_Z = 0.8
CUBE_JITTER = 0.03
DISTRACTOR_HALF = 0.02
#: Largest half edge of Lift's cube (robosuite samples 0.020-0.022).
CUBE_HALF_MAX = 0.022
MARGIN = 0.005
TOP_EXTENT = 0.8
SETTLE_STEPS = 50
SETTLE_TOLERANCE = 0.003
PARKING = (-1.2, 1.2, 0.02)


class _LiftWithDistractor(Lift):  # type: ignore[misc]
    """Lift plus a green 4 cm cube (``distractor``) and an orthographic top camera."""

    def _load_model(self) -> None:
        super()._load_model()
        self.distractor = BoxObject(
            name="distractor",
            size=[DISTRACTOR_HALF] * 3,
            rgba=[0.1, 0.7, 0.15, 1.0],
        )
        self.model.merge_objects([self.distractor])
        top = ET.Element(
            "camera",
            {
                "name": "pbs_top",
                "pos": f"0 0 {TABLE_Z + 1.0}",
                "quat": "1 0 0 0",
                "orthographic": "true",
                "fovy": str(TOP_EXTENT),
            },
        )
        self.model.worldbody.append(top)


class RobosuiteLiftScene(RobosuiteSceneBase):
    """robosuite Lift with one distractor cube, behind the :class:`~pytest_pbs.sim.Scene` protocol.

    Parameters
    ----------
    image_size
        Side of the square ``agentview`` image.
    horizon
        Default maximum control steps per rollout.
    cameras
        robosuite cameras rendered into each observation.
    """

    name = "robosuite-lift"
    action_label = "robosuite-lift"
    instruction = "lift the red cube"
    workspace = Workspace(xmin=-0.20, xmax=0.20, ymin=-0.20, ymax=0.20)

    def __init__(
        self,
        image_size: int = 84,
        horizon: int = 100,
        cameras: tuple[str, ...] | list[str] = ("agentview",),
    ) -> None:
        self.horizon = int(horizon)
        self.camera_names = tuple(cameras)
        self.image_size = int(image_size)
        use_camera = bool(self.camera_names)
        with seeded_global_rng(0):
            self.env = self._build(use_camera)
        self._gate_cameras()
        self._disable_costly_rendering()
        self._raw: dict[str, Any] = {}
        self._distractor_present = True
        self._distractor_joint = self.env.distractor.joints[0]
        with seeded_global_rng(0), self._no_images():
            self.env.reset()
        # Reference state of the feasibility check: cube at its nominal centre, distractor parked.
        sim = self.env.sim
        cube_z = TABLE_Z + float(self.env.cube.size[2]) + 0.001
        sim.data.set_joint_qpos(self.env.cube.joints[0], np.array([0, 0, cube_z, 1, 0, 0, 0]))
        sim.data.set_joint_qpos(self._distractor_joint, np.array([*PARKING, 1, 0, 0, 0]))
        sim.forward()
        self._nominal_qpos = np.asarray(self._data.qpos).copy()
        self._scratch = mujoco.MjData(self._model)

    def _build(self, use_camera: bool) -> _LiftWithDistractor:
        return _LiftWithDistractor(
            robots="Panda",
            has_renderer=False,
            has_offscreen_renderer=use_camera,
            use_camera_obs=use_camera,
            camera_names=list(self.camera_names) if use_camera else "agentview",
            camera_heights=self.image_size,
            camera_widths=self.image_size,
            control_freq=int(self.control_hz),
            horizon=100_000,
            ignore_done=True,
            hard_reset=False,
            reward_shaping=False,
        )

    @property
    def _sim(self) -> Any:
        return self.env.sim

    @property
    def _robosuite_env(self) -> Any:
        return self.env

    # ------------------------------------------------------------------ placement
    def _clear_of_cube(self, x: float, y: float) -> bool:
        reach = CUBE_HALF_MAX + DISTRACTOR_HALF + CUBE_JITTER + MARGIN
        return not (abs(x) < reach and abs(y) < reach)

    def is_feasible(self, x: float, y: float) -> bool:
        """Inside the workspace, clear of the cube's start region, and settles in place."""
        if not (math.isfinite(x) and math.isfinite(y)) or not self.workspace.contains(x, y):
            return False
        if not self._clear_of_cube(x, y):
            return False
        m, d = self._model, self._scratch
        mujoco.mj_resetData(m, d)
        d.qpos[:] = self._nominal_qpos
        adr = int(m.jnt_qposadr[m.joint(self._distractor_joint).id])
        d.qpos[adr : adr + 7] = [x, y, TABLE_Z + DISTRACTOR_HALF + 0.0005, 1, 0, 0, 0]
        mujoco.mj_forward(m, d)
        mujoco.mj_step(m, d, nstep=SETTLE_STEPS)
        return self._settle_error(d.qpos[adr : adr + 3], (x, y)) is None

    @staticmethod
    def _settle_error(pos: np.ndarray, xy: tuple[float, float]) -> str | None:
        drift = math.hypot(pos[0] - xy[0], pos[1] - xy[1])
        dz = abs(pos[2] - (TABLE_Z + DISTRACTOR_HALF))
        if drift > SETTLE_TOLERANCE or dz > SETTLE_TOLERANCE:
            return (
                f"distractor placed at ({xy[0]:.4f}, {xy[1]:.4f}) did not stay put: moved "
                f"{drift * 1000:.1f} mm sideways and {dz * 1000:.1f} mm in height while settling"
            )
        return None

    # ------------------------------------------------------------------ episode
    def reset(self, distractor_xy: tuple[float, float] | None, seed: int) -> Observation:
        """Reset Lift, jitter the cube from ``seed``, place the distractor and settle.

        Raises
        ------
        PlacementRejected
            If the distractor moved while settling.
        """
        rng = np.random.default_rng(int(seed))
        with seeded_global_rng(seed), self._no_images():
            self.env.reset()
            reset_grippers(self.env)
        sim = self.env.sim
        cube_xy = rng.uniform(-CUBE_JITTER, CUBE_JITTER, 2)
        cube_z = TABLE_Z + float(self.env.cube.size[2]) + 0.001
        sim.data.set_joint_qpos(self.env.cube.joints[0], np.array([*cube_xy, cube_z, 1, 0, 0, 0]))
        if distractor_xy is None:
            place = np.array([*PARKING, 1, 0, 0, 0])
            self._distractor_present = False
        else:
            dx, dy = float(distractor_xy[0]), float(distractor_xy[1])
            if not (math.isfinite(dx) and math.isfinite(dy)):
                raise PbsInputError(f"distractor position {distractor_xy!r} is not finite")
            reach = float(self.env.cube.size[0]) + DISTRACTOR_HALF
            if abs(dx - cube_xy[0]) < reach and abs(dy - cube_xy[1]) < reach:
                raise PlacementRejected(
                    f"distractor at ({dx:.4f}, {dy:.4f}) overlaps the cube at "
                    f"({cube_xy[0]:.4f}, {cube_xy[1]:.4f})"
                )
            place = np.array([dx, dy, TABLE_Z + DISTRACTOR_HALF + 0.0005, 1, 0, 0, 0])
            self._distractor_present = True
        sim.data.set_joint_qpos(self._distractor_joint, place)
        sim.data.set_joint_qvel(self._distractor_joint, np.zeros(6))
        sim.forward()
        with self._no_images():  # settle with the arm holding still (0.1 s)
            self.env.step(np.zeros(self.action_dim))
        self._raw, *_ = self.env.step(np.zeros(self.action_dim))
        if distractor_xy is not None:
            pos = sim.data.get_joint_qpos(self._distractor_joint)[:3]
            problem = self._settle_error(pos, (place[0], place[1]))
            if problem is not None:
                raise PlacementRejected(problem)
        cube_now = sim.data.get_joint_qpos(self.env.cube.joints[0])[:2]
        if math.hypot(cube_now[0] - cube_xy[0], cube_now[1] - cube_xy[1]) > SETTLE_TOLERANCE:
            raise PlacementRejected(
                f"the cube was pushed while settling (distractor at {distractor_xy!r})"
            )
        return self._observation()

    def success(self) -> bool:
        """robosuite's Lift success: the cube is more than 4 cm above the table."""
        return bool(self.env._check_success())

    def _state(self, raw: dict[str, Any]) -> np.ndarray:
        return np.concatenate(
            [raw["robot0_eef_pos"], raw["robot0_eef_quat"], raw["robot0_gripper_qpos"]]
        )

    # ------------------------------------------------------------------ views
    def top_view(self, size: int = 512) -> np.ndarray:
        """Orthographic view from above, image right = +x, image up = +y (the model's
        ``pbs_top`` camera, drawn by a renderer of its own)."""
        return self._render_top(size, "pbs_top")

    def top_view_extent(self) -> tuple[float, float, float, float]:
        """World rectangle the top view covers."""
        half = TOP_EXTENT / 2
        return (-half, half, -half, half)

    def world_to_top_view_pixels(self, x: float, y: float, size: int = 512) -> tuple[float, float]:
        """Pixel ``(column, row)`` of world ``(x, y)`` in :meth:`top_view`."""
        return top_view_pixels(self.top_view_extent(), x, y, size)

    # ------------------------------------------------------------------ privileged state
    def cube_position(self) -> np.ndarray:
        """True position of the red cube (privileged; for the expert)."""
        return np.asarray(self.env.sim.data.body_xpos[self.env.cube_body_id]).copy()

    def distractor_position(self) -> np.ndarray | None:
        """True position of the distractor, ``None`` if removed (for tests)."""
        if not self._distractor_present:
            return None
        return np.asarray(self.env.sim.data.get_joint_qpos(self._distractor_joint)[:3]).copy()

    def expert(self) -> Policy:
        """A fresh scripted OSC pick-and-lift expert."""
        return LiftExpert(self)

    def close(self) -> None:
        """Close the robosuite environment and top-view renderers."""
        self._close_top_renderers()
        self.env.close()


class LiftExpert:
    """Scripted pick-and-lift for :class:`RobosuiteLiftScene` (reads the true cube position).

    Parameters
    ----------
    scene
        The scene whose cube position the expert reads (never the distractor's).
    """

    _PHASES: tuple[tuple[str, float, int], ...] = (
        ("approach", -1.0, 40),
        ("descend", -1.0, 30),
        ("close", 1.0, 8),
        ("lift", 1.0, 1_000_000),
    )

    def __init__(self, scene: RobosuiteLiftScene) -> None:
        self.scene = scene
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Back to the first phase (a scripted expert draws nothing: ``seed`` unused)."""
        self._phase = 0
        self._steps = 0

    def select_action(self, observation: Observation) -> np.ndarray:
        """7-d OSC_POSE action: a P-controller on the end-effector position."""
        eef = np.asarray(observation[STATE_KEY][:3], dtype=np.float64)
        cube = self.scene.cube_position()
        name, grip, limit = self._PHASES[self._phase]
        if name == "approach":
            target = cube + np.array([0.0, 0.0, 0.10])
        elif name in ("descend", "close"):
            target = cube + np.array([0.0, 0.0, -0.005])
        else:
            target = np.array([eef[0], eef[1], TABLE_Z + 0.20])
        error = target - eef
        done = bool(self._steps >= limit)
        if name == "approach":
            done = done or bool(np.linalg.norm(error) < 0.01)
        elif name == "descend":
            done = done or bool(np.linalg.norm(error) < 0.006)
        if done and self._phase < len(self._PHASES) - 1:
            self._phase += 1
            self._steps = 0
        self._steps += 1
        action = np.zeros(7)
        action[:3] = np.clip(error * 10.0, -1.0, 1.0)
        action[6] = grip
        return action
