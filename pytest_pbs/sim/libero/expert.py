"""Scripted pick-and-place expert for LIBERO tasks, through LIBERO's own OSC_POSE controller.

It reads the true poses of the task's two objects of interest (the object to pick and the
one to put it on or in) from the simulator, never the distractor's, and the gripper's pose
from ``observation.state``. Each control step it sends LIBERO's 7-d delta action: a position
delta towards the current waypoint (proportional, capped), an orientation delta that holds
the gripper's start orientation (pointing down), and the gripper command.

Grasps: a bowl (``*bowl*``) is taken by its rim on the side facing +y, since the Panda's
fingers close along world y when it points down, so they straddle the bowl's wall; anything
else is taken from above at the centre of its collision box. The place point puts the
picked object's centre over the target's centre (over a basket: its middle, from higher up).

Where the distractor really is in the way (fingers land on it, the bowl is dropped on it) the
expert fails and that failure is recorded like any other. Deterministic for a given scene
state.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from pytest_pbs.core.interfaces import Observation
from pytest_pbs.sim.base import STATE_KEY

__all__ = ["LiberoExpert", "PrivilegedLibero", "axis_angle_to_matrix"]

#: LIBERO's OSC_POSE scales a unit action to 5 cm of position and 0.5 rad of rotation.
POS_SCALE = 0.05
ROT_SCALE = 0.5
#: Proportional gains (action per metre / per radian of error) and the cap on position actions.
POS_GAIN = 12.0
ROT_GAIN = 1.5
MAX_POS_ACTION = 0.6
#: Heights above the table top (metres).
HOVER = 0.12
#: How far inside the bowl's outer wall the fingers close (metres) and how deep below its rim.
RIM_INSET = 0.012
RIM_DEPTH = 0.025
#: A top grasp closes this far below the object's top (metres, at most half its height).
TOP_DEPTH = 0.03
#: The picked object is released this high above the target's top (metres).
RELEASE_CLEARANCE = 0.03

OPEN, CLOSE = -1.0, 1.0

# phase: (name, gripper, tolerance in metres (None: timed), maximum steps)
_PHASES: tuple[tuple[str, float, float | None, int], ...] = (
    ("approach", OPEN, 0.01, 80),
    ("descend", OPEN, 0.006, 40),
    ("close", CLOSE, None, 12),
    ("lift", CLOSE, 0.015, 40),
    ("transfer", CLOSE, 0.012, 80),
    ("lower", CLOSE, 0.01, 40),
    ("release", OPEN, None, 10),
    ("retreat", OPEN, 0.01, 1_000_000),
)


class PrivilegedLibero(Protocol):
    """What the expert reads from its scene (:class:`~pytest_pbs.sim.libero.LiberoScene`)."""

    pick_object: str
    place_target: str

    def object_position(self, name: str) -> np.ndarray:
        """World position of a movable object's root (metres)."""
        ...

    def object_box(self, name: str) -> tuple[float, float, float, float, float, float]:
        """World AABB ``(xmin, xmax, ymin, ymax, zmin, zmax)`` of an object's collision geoms."""
        ...


def axis_angle_to_matrix(vec: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (Rodrigues' formula).

    Parameters
    ----------
    vec
        Axis times angle (radians), shape ``(3,)``.
    """
    v = np.asarray(vec, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def _matrix_to_axis_angle(rot: np.ndarray) -> np.ndarray:
    cos = (float(np.trace(rot)) - 1.0) / 2.0
    angle = math.acos(min(1.0, max(-1.0, cos)))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    norm = float(np.linalg.norm(axis))
    if norm < 1e-9:  # angle near pi: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(rot) + 1.0) / 2.0, 0.0))
        return axis * angle
    return axis / norm * angle


class LiberoExpert:
    """Pick the task's first object of interest and put it on (in) the second.

    The :class:`~pytest_pbs.policies.Policy` protocol: ``reset()`` then ``select_action``
    per control step, 7-d LIBERO actions.

    Parameters
    ----------
    scene
        The scene whose objects of interest the expert reads (``pick_object``,
        ``place_target``, ``object_position``, ``object_box``).
    """

    def __init__(self, scene: PrivilegedLibero) -> None:
        self.scene = scene
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Start again from the first phase (the waypoints are read at the first step; a
        scripted expert draws nothing: ``seed`` unused)."""
        self._phase = 0
        self._phase_steps = 0
        self._reference: np.ndarray | None = None
        self._grasp: np.ndarray | None = None
        self._place: np.ndarray | None = None

    @property
    def phase(self) -> str:
        """Name of the current phase."""
        return _PHASES[self._phase][0]

    def _plan(self) -> None:
        scene = self.scene
        pick = scene.object_box(scene.pick_object)
        target = scene.object_box(scene.place_target)
        centre = np.array([(pick[0] + pick[1]) / 2, (pick[2] + pick[3]) / 2])
        if "bowl" in scene.pick_object:
            # Fingers close along world y: take the wall on the +y side between them.
            grasp_xy = np.array([centre[0], pick[3] - RIM_INSET])
            grasp_z = pick[5] - RIM_DEPTH
        else:
            grasp_xy = centre
            grasp_z = pick[5] - min(TOP_DEPTH, (pick[5] - pick[4]) / 2)
        offset = grasp_xy - centre  # the grasp point relative to the object's centre
        target_xy = np.array([(target[0] + target[1]) / 2, (target[2] + target[3]) / 2])
        below_grasp = grasp_z - pick[4]  # the object's bottom below the fingers
        release_z = target[5] + RELEASE_CLEARANCE + below_grasp
        if "basket" in scene.place_target:
            release_z = target[5] + 0.02 + below_grasp
        self._grasp = np.array([grasp_xy[0], grasp_xy[1], grasp_z])
        self._place = np.array([*(target_xy + offset), release_z])
        self._hover = max(pick[5], target[5]) + HOVER - 0.05

    def _waypoint(self, hand: np.ndarray) -> np.ndarray:
        assert self._grasp is not None and self._place is not None
        g, p, hover = self._grasp, self._place, self._hover
        name = self.phase
        if name == "approach":
            return np.array([g[0], g[1], hover])
        if name in ("descend", "close"):
            return g.copy()
        if name == "lift":
            return np.array([g[0], g[1], hover])
        if name == "transfer":
            return np.array([p[0], p[1], hover])
        if name in ("lower", "release"):
            return p.copy()
        return np.array([p[0], p[1], hover + 0.05])

    def select_action(self, observation: Observation) -> np.ndarray:
        """Return LIBERO's 7-d delta action for the next control step."""
        state = np.asarray(observation[STATE_KEY], dtype=np.float64).reshape(-1)
        hand, rot = state[:3], axis_angle_to_matrix(state[3:6])
        if self._reference is None:
            self._reference = rot
            self._plan()
        for _ in range(2):  # at most one phase change per step, re-evaluated once
            _name, _grip, tolerance, limit = _PHASES[self._phase]
            timed_out = self._phase_steps >= limit
            reached = tolerance is not None and (
                float(np.linalg.norm(self._waypoint(hand) - hand)) < tolerance
            )
            if (reached or timed_out) and self._phase < len(_PHASES) - 1:
                self._phase += 1
                self._phase_steps = 0
                continue
            break
        error = self._waypoint(hand) - hand
        move = np.clip(error * POS_GAIN / (POS_SCALE * 10.0), -MAX_POS_ACTION, MAX_POS_ACTION)
        turn = _matrix_to_axis_angle(self._reference @ rot.T)
        twist = np.clip(turn * ROT_GAIN / ROT_SCALE, -0.5, 0.5)
        self._phase_steps += 1
        grip = _PHASES[self._phase][1]
        return np.array([*move, *twist, grip], dtype=np.float64)
