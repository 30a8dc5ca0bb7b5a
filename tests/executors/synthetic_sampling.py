"""Test doubles for seeded sampling policies: a one-number task whose outcome depends on the
actions a policy samples, and three policies that sample (``synthetic_*`` throughout: no
simulator and no real policy are involved).

- :class:`synthetic_SeededPolicy` draws from a generator it seeds in ``reset(seed=...)``;
- :class:`synthetic_BatchedSeededPolicy` keeps one such generator per slot
  (``reset_slot(slot, seed)``), answering every slot in one call;
- :class:`synthetic_GlobalPolicy` takes no seed and draws from Python's, numpy's and torch's
  global generators, which the runner seeds per rollout at B = 1 only.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np

from pytest_pbs.core.workspace import Workspace


class synthetic_DriftScene:
    """Test double: the state drifts by each action for 6 steps; the rollout succeeds when the
    final state ends near 0, which a distractor in the left half makes harder."""

    name = "synthetic-drift"
    instruction = "stay near zero"
    horizon = 6
    camera_names = ()
    action_dim = 1
    control_hz = 10.0
    workspace = Workspace(0.0, 1.0, 0.0, 1.0)

    def __init__(self) -> None:
        self.xy: tuple[float, float] | None = None
        self.state = 0.0
        self.t = 0

    def _observation(self) -> dict[str, Any]:
        return {"observation.state": np.array([self.state], dtype=np.float32), "task": "drift"}

    def reset(self, xy: tuple[float, float] | None, seed: int) -> dict[str, Any]:
        self.xy, self.t = xy, 0
        self.state = float(np.random.default_rng(seed).normal(0.0, 0.2))
        return self._observation()

    def step(self, action: Any) -> tuple[dict[str, Any], bool]:
        self.state += float(np.asarray(action).reshape(-1)[0])
        self.t += 1
        return self._observation(), self.t >= self.horizon

    def success(self) -> bool:
        band = 0.5 if self.xy is not None and self.xy[0] < 0.5 else 1.0
        return abs(self.state) < band

    def is_feasible(self, x: float, y: float) -> bool:
        return True

    def top_view(self, size: int = 512) -> Any:
        return np.full((size, size, 3), 40, dtype=np.uint8)

    def top_view_extent(self) -> tuple[float, float, float, float]:
        return (0.0, 1.0, 0.0, 1.0)


class synthetic_SeededPolicy:
    """Test double: Gaussian actions from a generator seeded with the rollout's seed."""

    def __init__(self) -> None:
        self.rng = np.random.default_rng()

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def select_action(self, observation: dict[str, Any]) -> np.ndarray:
        return np.array([self.rng.normal(0.0, 0.4)])


class synthetic_BatchedSeededPolicy:
    """Test double: one call for every slot, each slot's noise from its own seeded generator."""

    def __init__(self) -> None:
        self.rngs: dict[int, np.random.Generator] = {}

    def reset_slot(self, slot: int, seed: int | None = None) -> None:
        self.rngs[slot] = np.random.default_rng(seed)

    def select_actions(self, observations: dict[int, Any]) -> dict[int, np.ndarray]:
        return {slot: np.array([self.rngs[slot].normal(0.0, 0.4)]) for slot in observations}


class synthetic_GlobalPolicy:
    """Test double: takes no seed; its actions mix draws from Python's ``random``, numpy's
    global ``np.random`` and torch's global generator."""

    def __init__(self) -> None:
        import torch

        self.torch = torch

    def reset(self) -> None:
        pass

    def select_action(self, observation: dict[str, Any]) -> np.ndarray:
        noise = random.gauss(0.0, 0.2) + np.random.normal(0.0, 0.2)  # noqa: NPY002
        noise += float(self.torch.randn(()).item()) * 0.2
        return np.array([noise])
