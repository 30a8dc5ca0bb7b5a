"""Run one rollout: a policy in a scene from a distractor position and seed, errors isolated.

An exception in the policy or the simulator, a non-finite action or state, or a rejected
placement is an *error* outcome: recorded with its message, excluded from the statistics,
shown in the report, and never raised to the caller.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from pytest_pbs.core.seeding import Position
from pytest_pbs.deadline import RolloutDeadline, RolloutTimeout
from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import Policy
from pytest_pbs.sim.base import STATE_KEY, Scene

__all__ = ["RolloutResult", "run_rollout"]


@dataclass(frozen=True)
class RolloutResult:
    """Outcome of one rollout.

    Attributes
    ----------
    failed : bool
        The policy did not accomplish the task within the horizon. ``False`` for an error
        outcome (errors are neither successes nor failures).
    success : bool
        The scene reported success. ``failed == (not success)`` unless ``error`` is set.
    steps : int
        Control steps taken.
    error : str or None
        ``"<ExceptionType>: <message>"`` if the rollout ended in an error, else ``None``.
    wall_time : float
        Seconds for the whole rollout (reset included).
    sim_time : float
        Seconds spent in ``scene.reset`` and ``scene.step`` (physics and rendering).
    policy_time : float
        Seconds spent in ``policy.reset`` and ``policy.select_action``.
    render_time : float or None
        Seconds of ``sim_time`` spent rendering cameras, if the scene reports it.
    x, y : float or None
        Distractor position (metres, world frame); ``None`` when the distractor was removed.
    seed : int
        Seed the scene was reset with.
    """

    failed: bool
    success: bool
    steps: int
    error: str | None
    wall_time: float
    sim_time: float
    policy_time: float
    render_time: float | None
    x: float | None
    y: float | None
    seed: int

    @property
    def is_error(self) -> bool:
        """Whether this is an error outcome."""
        return self.error is not None

    def as_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dictionary."""
        return asdict(self)


def _describe(exc: BaseException) -> str:
    message = str(exc).strip() or repr(exc)
    return f"{type(exc).__name__}: {message}"


def _resolve(
    position: Position | tuple[float, float] | None, seed: int | None
) -> tuple[tuple[float, float] | None, int]:
    if isinstance(position, Position):
        xy: tuple[float, float] | None = (float(position.x), float(position.y))
        resolved = position.seed if seed is None else seed
    elif position is None:
        xy = None
        resolved = 0 if seed is None else seed
    else:
        try:
            x, y = position
            xy = (float(x), float(y))
        except (TypeError, ValueError):
            raise PbsInputError(
                f"distractor position must be a Position, an (x, y) pair or None, got {position!r}"
            ) from None
        resolved = 0 if seed is None else seed
    if isinstance(resolved, bool) or not isinstance(resolved, (int, np.integer)):
        raise PbsInputError(f"rollout seed must be an integer, got {resolved!r}")
    return xy, int(resolved)


def run_rollout(
    scene: Scene,
    policy: Policy,
    position: Position | tuple[float, float] | None,
    seed: int | None = None,
    horizon: int | None = None,
) -> RolloutResult:
    """Run ``policy`` in ``scene`` with the distractor at ``position``, up to ``horizon`` steps.

    Parameters
    ----------
    scene
        The scene (it is reset here).
    policy
        The policy (``reset()`` is called before the first step).
    position
        A :class:`~pytest_pbs.core.seeding.Position` (its seed is used unless ``seed`` is
        given), an ``(x, y)`` pair in metres, or ``None`` to remove the distractor.
    seed
        Scene seed; default ``position.seed`` for a Position, else 0.
    horizon
        Maximum control steps; default ``scene.horizon``.

    Returns
    -------
    RolloutResult
        Never raises for policy or simulator problems: those become ``error`` outcomes.

    Raises
    ------
    PbsInputError
        Only for malformed arguments (a position that is not a pair, a bad horizon).
    """
    xy, resolved_seed = _resolve(position, seed)
    limit = scene.horizon if horizon is None else horizon
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise PbsInputError(f"rollout horizon must be an integer >= 1, got {limit!r}")

    render_before = getattr(scene, "render_time_total", None)
    sim_time = 0.0
    policy_time = 0.0
    steps = 0
    success = False
    error: str | None = None
    start = time.perf_counter()
    deadline = RolloutDeadline()  # --pbs-rollout-timeout: a hung call raises RolloutTimeout
    try:
        deadline.start()
        t0 = time.perf_counter()
        observation = scene.reset(xy, resolved_seed)
        t1 = time.perf_counter()
        sim_time += t1 - t0
        policy.reset()
        policy_time += time.perf_counter() - t1
        for _ in range(limit):
            t0 = time.perf_counter()
            action = np.asarray(policy.select_action(observation), dtype=np.float64)
            t1 = time.perf_counter()
            policy_time += t1 - t0
            if not np.all(np.isfinite(action)):
                raise FloatingPointError(
                    f"policy returned a non-finite action {action.reshape(-1).tolist()}"
                )
            observation, done = scene.step(action)
            sim_time += time.perf_counter() - t1
            steps += 1
            state = np.asarray(observation.get(STATE_KEY, ()), dtype=np.float64)
            if not np.all(np.isfinite(state)):
                raise FloatingPointError(f"simulator returned a non-finite state {state.tolist()}")
            if done:
                break
        success = bool(scene.success())
        deadline.cancel()
    except (Exception, RolloutTimeout) as exc:
        deadline.cancel()
        error = _describe(exc)
        success = False
    finally:
        deadline.cancel()
    wall = time.perf_counter() - start
    render_after = getattr(scene, "render_time_total", None)
    render_time: float | None = None
    if isinstance(render_before, float) and isinstance(render_after, float):
        render_time = render_after - render_before
    return RolloutResult(
        failed=error is None and not success,
        success=success,
        steps=steps,
        error=error,
        wall_time=wall,
        sim_time=sim_time,
        policy_time=policy_time,
        render_time=render_time,
        x=None if xy is None else xy[0],
        y=None if xy is None else xy[1],
        seed=resolved_seed,
    )
