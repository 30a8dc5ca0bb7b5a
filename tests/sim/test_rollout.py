"""The rollout runner: outcomes, timings, and error isolation."""

from __future__ import annotations

import numpy as np
import pytest

from pytest_pbs.core.seeding import Position
from pytest_pbs.errors import PbsInputError
from pytest_pbs.run.rollout import RolloutResult, run_rollout

pytestmark = pytest.mark.sim


class Raising:
    def __init__(self, after: int) -> None:
        self.after = after
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def select_action(self, observation: dict) -> np.ndarray:
        self.calls += 1
        if self.calls > self.after:
            raise RuntimeError("policy exploded")
        return np.array([*observation["observation.state"][:3], -1.0])


class ReturnsNan:
    def reset(self) -> None:
        pass

    def select_action(self, observation: dict) -> np.ndarray:
        return np.array([np.nan, 0.0, 0.1, 0.0])


class Idle:
    def reset(self) -> None:
        pass

    def select_action(self, observation: dict) -> np.ndarray:
        return np.array([*observation["observation.state"][:3], -1.0])


def test_expert_rollout_succeeds(tabletop) -> None:
    result = run_rollout(tabletop, tabletop.expert(), Position(x=0.15, y=0.2, seed=4))
    assert isinstance(result, RolloutResult)
    assert result.success and not result.failed and result.error is None
    assert result.seed == 4 and result.x == 0.15 and result.y == 0.2
    assert 0 < result.steps < tabletop.horizon
    assert result.wall_time >= result.sim_time > 0
    assert result.render_time is not None and 0 < result.render_time <= result.sim_time
    assert set(result.as_dict()) >= {"failed", "steps", "error", "wall_time"}


def test_idle_policy_fails_at_horizon(tabletop) -> None:
    result = run_rollout(tabletop, Idle(), (0.15, 0.2), seed=0, horizon=10)
    assert result.failed and not result.success and result.error is None
    assert result.steps == 10


def test_raising_policy_is_an_error_outcome_and_run_continues(tabletop) -> None:
    bad = run_rollout(tabletop, Raising(after=3), (0.15, 0.2), seed=0)
    assert bad.error is not None and bad.error.startswith("RuntimeError: policy exploded")
    assert not bad.failed and not bad.success and bad.steps == 3
    good = run_rollout(tabletop, tabletop.expert(), (0.15, 0.2), seed=0)
    assert good.success and good.error is None


def test_nan_action_is_an_error_outcome(tabletop) -> None:
    result = run_rollout(tabletop, ReturnsNan(), (0.15, 0.2), seed=0)
    assert result.error is not None and "non-finite action" in result.error
    assert result.error.startswith("FloatingPointError")
    assert not result.failed and result.steps == 0


def test_rejected_placement_is_an_error_outcome(tabletop) -> None:
    result = run_rollout(tabletop, tabletop.expert(), tabletop.layout.base_xy, seed=0)
    assert result.error is not None and result.error.startswith("PlacementRejected")
    assert not result.failed


def test_simulator_exception_is_an_error_outcome(tabletop, monkeypatch) -> None:
    def broken(action: np.ndarray) -> tuple[dict, bool]:
        raise ValueError("mj_step blew up")

    monkeypatch.setattr(tabletop, "step", broken)
    result = run_rollout(tabletop, Idle(), (0.15, 0.2), seed=0)
    assert result.error == "ValueError: mj_step blew up"


def test_nan_state_is_an_error_outcome(tabletop, monkeypatch) -> None:
    real_step = tabletop.step

    def nan_state(action: np.ndarray) -> tuple[dict, bool]:
        obs, done = real_step(action)
        obs["observation.state"] = np.full(4, np.nan, dtype=np.float32)
        return obs, done

    monkeypatch.setattr(tabletop, "step", nan_state)
    result = run_rollout(tabletop, Idle(), (0.15, 0.2), seed=0)
    assert result.error is not None and "non-finite state" in result.error


def test_bad_arguments_raise(tabletop) -> None:
    with pytest.raises(PbsInputError):
        run_rollout(tabletop, Idle(), "here", seed=0)  # type: ignore[arg-type]
    with pytest.raises(PbsInputError):
        run_rollout(tabletop, Idle(), (0.1, 0.2), seed=0, horizon=0)
