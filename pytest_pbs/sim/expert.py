"""Scripted expert for the native tabletop scene: a state machine over privileged state.

It reads the true position of the red cube and of the bowl from the scene (never the
distractor's) and the grasp point from ``observation.state``; it is deterministic given the
scene's seed. Where the distractor really is in the way (fingers land on it), it fails and the
failure is recorded like any other.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from pytest_pbs.core.interfaces import Observation, Policy, select_each
from pytest_pbs.sim.base import STATE_KEY

__all__ = ["PrivilegedTabletop", "SceneExperts", "TabletopExpert"]


class PrivilegedTabletop(Protocol):
    """What the expert reads from its scene: the true target and bowl positions.

    :class:`~pytest_pbs.sim.tabletop.TabletopScene` provides both; the expert never imports the
    scene module (the scene imports the expert), so the two modules form no import cycle.
    """

    def target_position(self) -> np.ndarray:
        """World position of the target cube's centre (metres)."""
        ...

    def bowl_position(self) -> np.ndarray:
        """World position of the bowl's centre at table height (metres)."""
        ...


#: Height of the grasp point while travelling (metres).
HOVER_Z = 0.11
#: Height of the grasp point when releasing above the bowl (metres).
RELEASE_Z = 0.065
#: Maximum motion of the commanded target per control step (metres; 0.4 m/s at 20 Hz).
MAX_STEP = 0.02

OPEN, CLOSE = -1.0, 1.0

# phase: (name, gripper, max control steps before moving on anyway)
_PHASES: tuple[tuple[str, float, int], ...] = (
    ("approach", OPEN, 30),
    ("descend", OPEN, 15),
    ("close", CLOSE, 6),
    ("lift", CLOSE, 15),
    ("transfer", CLOSE, 30),
    ("lower", CLOSE, 10),
    ("release", OPEN, 5),
    ("retreat", OPEN, 1_000_000),
)


class TabletopExpert:
    """Pick the red cube and put it in the bowl (the :class:`~pytest_pbs.policies.Policy` protocol).

    Parameters
    ----------
    scene
        The scene whose privileged state (target cube and bowl position) the expert reads.
    """

    def __init__(self, scene: PrivilegedTabletop) -> None:
        self.scene = scene
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Start again from the first phase (a scripted expert draws nothing: ``seed`` unused)."""
        self._phase = 0
        self._phase_steps = 0
        self._cmd: np.ndarray | None = None

    @property
    def phase(self) -> str:
        """Name of the current phase."""
        return _PHASES[self._phase][0]

    def _waypoint(self) -> np.ndarray:
        cube = self.scene.target_position()
        bowl = self.scene.bowl_position()
        name = self.phase
        if name == "approach":
            return np.array([cube[0], cube[1], HOVER_Z])
        if name in ("descend", "close"):
            return np.array([cube[0], cube[1], cube[2]])
        if name == "lift":
            assert self._cmd is not None
            return np.array([self._cmd[0], self._cmd[1], HOVER_Z])
        if name == "transfer":
            return np.array([bowl[0], bowl[1], HOVER_Z])
        if name in ("lower", "release"):
            return np.array([bowl[0], bowl[1], RELEASE_Z])
        return np.array([bowl[0], bowl[1], HOVER_Z + 0.04])

    def select_action(self, observation: Observation) -> np.ndarray:
        """Return ``[x, y, z, grip]`` for the scene's next control step."""
        hand = np.asarray(observation[STATE_KEY][:3], dtype=np.float64)
        if self._cmd is None:
            self._cmd = hand.copy()
        for _ in range(2):  # at most one phase change per step, re-evaluated once
            name, _grip, limit = _PHASES[self._phase]
            target = self._waypoint()
            reached_cmd = np.linalg.norm(target - self._cmd) < 1e-6
            close_enough = np.linalg.norm(target - hand) < (0.004 if name == "descend" else 0.01)
            timed_out = self._phase_steps >= limit
            timed_phase = name in ("close", "release")
            done = timed_out if timed_phase else (reached_cmd and close_enough) or timed_out
            if done and self._phase < len(_PHASES) - 1:
                self._phase += 1
                self._phase_steps = 0
                continue
            break
        target = self._waypoint()
        delta = target - self._cmd
        dist = float(np.linalg.norm(delta))
        if dist > MAX_STEP:
            delta *= MAX_STEP / dist
        self._cmd = self._cmd + delta
        self._phase_steps += 1
        grip = _PHASES[self._phase][1]
        return np.array([*self._cmd, grip], dtype=np.float64)


class SceneExperts:
    """The scripted expert of each slot's scene, behind the batched policy interface.

    The runner binds every slot to its scene (``bind_scene``) before the first episode; each
    slot then gets ``scene.expert()`` of its own scene, reset when an episode starts there.
    The class itself is a picklable zero-argument factory, e.g. for ``pbs_cell.run(policy=
    SceneExperts)``.
    """

    def __init__(self) -> None:
        self.experts: dict[int, Policy] = {}

    def __repr__(self) -> str:
        return f"SceneExperts({len(self.experts)} slots)"

    def bind_scene(self, slot: int, scene: Any) -> None:
        """Give ``slot`` the expert of ``scene`` (kept while the slot's scene stays the same)."""
        current = self.experts.get(slot)
        if current is None or getattr(current, "scene", None) is not scene:
            self.experts[slot] = scene.expert()

    def reset_slot(self, slot: int) -> None:
        """Start the slot's expert from its first phase."""
        self.experts[slot].reset()

    def select_actions(self, observations: Mapping[int, Observation]) -> dict[int, np.ndarray]:
        """Each slot's expert answers its own observation."""
        return select_each(self.experts, observations)
