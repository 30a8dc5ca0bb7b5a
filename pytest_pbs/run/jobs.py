"""What a rollout is given and what it gives back: :class:`RolloutJob`, :class:`RolloutResult`.

Plain data shared by the lockstep runner (:mod:`pytest_pbs.run.lockstep`), the public
:func:`~pytest_pbs.run.rollout.run_rollouts` and the executors (a Ray actor returns these).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import SupportsIndex

import numpy as np

from pytest_pbs.core.seeding import Position
from pytest_pbs.errors import PbsInputError

__all__ = ["RolloutJob", "RolloutResult", "checked_steps", "describe_error", "rollout_jobs"]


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
        Seconds from the rollout's reset to its end (in lockstep, other slots' steps
        interleave with its own).
    sim_time : float
        Seconds spent in ``scene.reset`` and ``scene.step`` (physics and rendering).
    policy_time : float
        Seconds spent in ``policy.reset`` and ``policy.select_action``; a batched call's
        time is shared equally among the slots it answered.
    render_time : float or None
        Seconds of ``sim_time`` spent rendering cameras, if the scene reports it.
    x, y : float or None
        Distractor position (metres, world frame); ``None`` when the distractor was removed.
    seed : int
        Seed the scene and the policy were reset with.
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

    def as_dict(self) -> dict[str, object]:
        """The fields as a JSON-ready dictionary."""
        return asdict(self)


def checked_steps(steps: object, where: str) -> int | None:
    """A rollout's ``steps`` as recorded (``pbs_cell.record(..., steps=n)``): ``None``, or an
    integer >= 0.

    Raises
    ------
    PbsInputError
        For a bool, a non-integer or a negative number, prefixed by ``where``.
    """
    if steps is None:
        return None
    if not isinstance(steps, bool) and isinstance(steps, SupportsIndex) and int(steps) >= 0:
        return int(steps)
    raise PbsInputError(f"{where}: steps must be an integer >= 0, got {steps!r}")


def describe_error(exc: BaseException) -> str:
    """``"<ExceptionType>: <message>"``, the text of an error outcome."""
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


@dataclass(frozen=True)
class RolloutJob:
    """One rollout to run: where the distractor goes and its seed.

    Attributes
    ----------
    xy : tuple of float or None
        Distractor position (metres, world frame); ``None`` removes the distractor.
    seed : int
        Seed the scene is reset with, and the policy where its reset takes one (see
        :mod:`pytest_pbs.run.lockstep`).
    """

    xy: tuple[float, float] | None
    seed: int

    @classmethod
    def of(
        cls, position: Position | tuple[float, float] | None, seed: int | None = None
    ) -> RolloutJob:
        """The job for ``position`` (a Position's own seed unless ``seed`` is given; else 0).

        Raises
        ------
        PbsInputError
            If ``position`` is not a Position, an ``(x, y)`` pair or None, or the seed is
            not an integer.
        """
        xy, resolved = _resolve(position, seed)
        return cls(xy, resolved)


def rollout_jobs(positions: Iterable[Position], distractor: bool = True) -> list[RolloutJob]:
    """One job per position, with the position's seed; ``distractor=False`` removes it.

    The control arm of ``--pbs-control`` runs the same seeds with the distractor removed.
    """
    return [RolloutJob(RolloutJob.of(p).xy if distractor else None, p.seed) for p in positions]
