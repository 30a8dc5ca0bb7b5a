"""Test doubles for the Ray executor: a one-number task whose outcome and episode length come
only from the rollout's seed and the distractor position, and whose steps take a set time (so
a test can remove a node while rollouts are running).

``synthetic_*`` throughout: no simulator and no policy are involved.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pytest_pbs.core.workspace import Workspace


class SyntheticSlowScene:
    """Test double: the episode lasts 3..11 steps (from the seed), each ``step_s`` seconds;
    it fails more often with the distractor in the lower-left quarter, never without one."""

    name = "synthetic-slow"
    instruction = "reach"
    horizon = 20
    camera_names = ()
    action_dim = 1
    control_hz = 10.0
    workspace = Workspace(0.0, 1.0, 0.0, 1.0)

    def __init__(self, step_s: float = 0.0) -> None:
        self.step_s = step_s
        self.xy: tuple[float, float] | None = None
        self.t = 0
        self.length = 1
        self.unlucky = 0.0

    def reset(self, xy: tuple[float, float] | None, seed: int) -> dict[str, Any]:
        rng = np.random.default_rng(seed)
        self.length = int(rng.integers(3, 12))
        self.unlucky = float(rng.random())
        self.xy, self.t = xy, 0
        return {"observation.state": np.array([0.0], dtype=np.float32), "task": "reach"}

    def step(self, action: Any) -> tuple[dict[str, Any], bool]:
        if self.step_s:
            time.sleep(self.step_s)
        self.t += 1
        obs = {"observation.state": np.array([float(self.t)], dtype=np.float32), "task": "reach"}
        return obs, self.t >= self.length

    def success(self) -> bool:
        if self.xy is None:
            return True
        blind = self.xy[0] < 0.5 and self.xy[1] < 0.5
        return self.unlucky > (0.8 if blind else 0.1)

    def is_feasible(self, x: float, y: float) -> bool:
        return True

    def top_view(self, size: int = 512) -> Any:
        return np.zeros((size, size, 3), dtype=np.uint8)

    def top_view_extent(self) -> tuple[float, float, float, float]:
        return (0.0, 1.0, 0.0, 1.0)


class SyntheticBatchedPolicy:
    """Test double: the same action for every slot, in one call."""

    def reset_slot(self, slot: int) -> None:
        pass

    def select_actions(self, observations: dict[int, Any]) -> dict[int, Any]:
        return {slot: np.array([1.0]) for slot in observations}
