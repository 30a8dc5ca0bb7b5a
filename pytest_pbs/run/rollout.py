"""Run rollouts: a policy in scenes from distractor positions and seeds, errors isolated.

:func:`run_rollouts` steps B scenes in lockstep (one *slot* each) and asks the policy once
per control step for every running slot (:class:`~pytest_pbs.policies.base.BatchedPolicy`);
a rollout that ends frees its slot for the next job. :func:`run_rollout` is the one-rollout
case (one scene, one slot).

Each rollout's outcome depends only on its own position and seed: the scene is reset with
that seed, the policy's slot is reset, and a batched policy answers each slot from that
slot's observations alone. Which slot a job runs in, and which jobs share a call, changes
nothing but floating-point rounding in a batched forward pass.

An exception in the policy or the simulator, a non-finite action or state, or a rejected
placement is an *error* outcome: recorded with its message, excluded from the statistics,
shown in the report, and never raised to the caller. Errors are isolated per slot.
"""

from __future__ import annotations

import contextlib
import pickle
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from pytest_pbs.core.lifetime import long_lived_allocations
from pytest_pbs.core.seeding import Position
from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import (
    BatchedPolicy,
    EpisodeOutcome,
    Observation,
    Policy,
    PolicyPerSlot,
    SlotErrors,
    as_batched,
)
from pytest_pbs.run.deadline import RolloutDeadline, RolloutTimeout, default_timeout
from pytest_pbs.sim.base import STATE_KEY, Scene

__all__ = [
    "FactoryCache",
    "RolloutJob",
    "RolloutResult",
    "factory_key",
    "rollout_jobs",
    "run_rollout",
    "run_rollouts",
]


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


@dataclass(frozen=True)
class RolloutJob:
    """One rollout to run: where the distractor goes and the scene seed.

    Attributes
    ----------
    xy : tuple of float or None
        Distractor position (metres, world frame); ``None`` removes the distractor.
    seed : int
        Seed the scene is reset with.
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


@dataclass
class _Episode:
    """A rollout running in one slot (mutable bookkeeping of the runner)."""

    index: int
    job: RolloutJob
    start: float
    render_before: float | None
    observation: Observation = field(default_factory=dict)
    steps: int = 0
    sim_time: float = 0.0
    policy_time: float = 0.0


def _render_total(scene: Scene) -> float | None:
    value = getattr(scene, "render_time_total", None)
    return value if isinstance(value, float) else None


def _check_horizon(limit: object) -> int:
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise PbsInputError(f"rollout horizon must be an integer >= 1, got {limit!r}")
    return limit


def run_rollouts(
    scenes: Sequence[Scene],
    policy: Policy | BatchedPolicy,
    jobs: Sequence[RolloutJob],
    horizon: int | None = None,
) -> list[RolloutResult]:
    """Run every job, ``len(scenes)`` at a time in lockstep; results in the order of ``jobs``.

    Parameters
    ----------
    scenes
        One scene per slot (B = ``len(scenes)``; fewer are used when there are fewer jobs or
        the policy caps ``max_slots``). Each is reset here before each of its rollouts.
    policy
        A :class:`~pytest_pbs.policies.base.BatchedPolicy`, or a plain
        :class:`~pytest_pbs.policies.base.Policy` (run one slot at a time through
        :class:`~pytest_pbs.policies.base.SerialSlots`; wrap it with
        :func:`~pytest_pbs.policies.base.as_batched` and a factory for B instances).
    jobs
        The rollouts (:func:`rollout_jobs` makes them from a cell's positions). A slot whose
        rollout ended takes the next job at once.
    horizon
        Maximum control steps per rollout; default each scene's ``horizon``.

    Returns
    -------
    list of RolloutResult
        One per job. Never raises for policy or simulator problems: those become ``error``
        outcomes of the slots they hit (a policy that cannot tell which slot failed fails
        every slot of that call). ``end_slot(slot, outcome)`` (else ``end_episode(outcome)``)
        is called on the policy, when it has one, as each rollout ends.

    Raises
    ------
    PbsInputError
        For malformed arguments (no scene, a bad horizon, a job that is not a RolloutJob).
    """
    if not scenes:
        raise PbsInputError("run_rollouts needs at least one scene")
    limits = [_check_horizon(scene.horizon if horizon is None else horizon) for scene in scenes]
    for job in jobs:
        if not isinstance(job, RolloutJob):
            raise PbsInputError(f"run_rollouts takes RolloutJob items, got {job!r}")
    batched = as_batched(policy)
    cap = getattr(batched, "max_slots", None)
    n_slots = min(len(scenes), len(jobs), cap if isinstance(cap, int) and cap >= 1 else len(jobs))
    results: list[RolloutResult | None] = [None] * len(jobs)
    if n_slots == 0:
        return []
    bind = getattr(batched, "bind_scene", None)
    if callable(bind):
        for slot in range(n_slots):
            bind(slot, scenes[slot])
    end_slot = getattr(batched, "end_slot", None)
    end_episode = getattr(batched, "end_episode", None)
    if not callable(end_slot) and callable(end_episode):
        # a batched policy with the one-episode hook only: tell it every outcome, slot aside
        def end_slot(slot: int, outcome: EpisodeOutcome) -> None:
            end_episode(outcome)

    pending = deque(range(len(jobs)))
    active: dict[int, _Episode] = {}
    # --pbs-rollout-timeout: each blocking call gets what is left of its rollouts' time
    limit_s = default_timeout()

    def deadline(*episodes: _Episode) -> RolloutDeadline:
        if limit_s is None:
            return RolloutDeadline(None)
        now = time.perf_counter()
        left = min(limit_s - (now - e.start) for e in episodes)
        return RolloutDeadline(max(left, 1e-3))

    def finish(slot: int, episode: _Episode, success: bool, error: str | None) -> None:
        active.pop(slot, None)
        if callable(end_slot):
            try:
                end_slot(slot, EpisodeOutcome(success and error is None, episode.steps, error))
            except Exception as exc:  # a failing hook fails its rollout, not the others
                error = error or f"{_describe(exc)} (raised by the policy's end_slot)"
        render_after = _render_total(scenes[slot])
        render_time = None
        if episode.render_before is not None and render_after is not None:
            render_time = render_after - episode.render_before
        xy = episode.job.xy
        results[episode.index] = RolloutResult(
            failed=error is None and not success,
            success=success and error is None,
            steps=episode.steps,
            error=error,
            wall_time=time.perf_counter() - episode.start,
            sim_time=episode.sim_time,
            policy_time=episode.policy_time,
            render_time=render_time,
            x=None if xy is None else xy[0],
            y=None if xy is None else xy[1],
            seed=episode.job.seed,
        )

    def start(slot: int) -> bool:
        """Start the next pending job in ``slot``; False when none is left."""
        scene = scenes[slot]
        while pending:
            index = pending.popleft()
            job = jobs[index]
            episode = _Episode(index, job, time.perf_counter(), _render_total(scene))
            timer = deadline(episode)
            try:
                timer.start()
                t0 = time.perf_counter()
                episode.observation = scene.reset(job.xy, job.seed)
                t1 = time.perf_counter()
                episode.sim_time += t1 - t0
                batched.reset_slot(slot)
                episode.policy_time += time.perf_counter() - t1
                timer.cancel()
            except (Exception, RolloutTimeout) as exc:
                timer.cancel()
                finish(slot, episode, False, _describe(exc))
                continue
            finally:
                timer.cancel()
            active[slot] = episode
            return True
        return False

    # Episodes start only on ticks that are multiples of the policy's chunk length, so that
    # the slots of a chunking policy run out of actions on the same ticks and share one
    # forward pass; a freed slot waits at most period - 1 ticks (and costs nothing then).
    period = getattr(batched, "sync_period", 1)
    period = period if isinstance(period, int) and period >= 1 else 1
    # Frames nobody looks at are not drawn: where the policy says it will not read a slot's
    # next observation (a chunking policy with actions left in that slot's queue) and the
    # scene can step without rendering, the step's observation carries no images. The
    # physics is the same either way, so the outcomes are too.
    reads = getattr(batched, "reads_next_observation", None)
    blind_steps = [getattr(scene, "step_without_images", None) for scene in scenes]
    free = list(range(n_slots))
    tick = 0
    while True:
        if not active:
            tick = 0
        if free and pending and tick % period == 0:
            for slot in sorted(free):
                if start(slot):
                    free.remove(slot)
        if not active:
            break
        slots = sorted(active)
        t0 = time.perf_counter()
        errors: dict[int, str] = {}
        timer = deadline(*(active[slot] for slot in slots))
        try:
            timer.start()
            actions: Mapping[int, Any] = batched.select_actions(
                {slot: active[slot].observation for slot in slots}
            )
            timer.cancel()
        except RolloutTimeout as exc:  # the call hung: every slot it served times out
            timer.cancel()
            actions = {}
            errors = dict.fromkeys(slots, _describe(exc))
        except SlotErrors as exc:
            actions = exc.actions
            errors = {slot: _describe(err) for slot, err in exc.errors.items()}
        except Exception as exc:
            actions = {}
            errors = dict.fromkeys(slots, _describe(exc))
        finally:
            timer.cancel()
        share = (time.perf_counter() - t0) / len(slots)
        for slot in slots:
            episode = active[slot]
            episode.policy_time += share
            if slot in errors:
                finish(slot, episode, False, errors[slot])
                free.append(slot)
                continue
            scene = scenes[slot]
            timer = deadline(episode)
            try:
                timer.start()
                if slot not in actions:
                    raise KeyError(f"the batched policy returned no action for slot {slot}")
                action = np.asarray(actions[slot], dtype=np.float64)
                if not np.all(np.isfinite(action)):
                    raise FloatingPointError(
                        f"policy returned a non-finite action {action.reshape(-1).tolist()}"
                    )
                blind = blind_steps[slot]
                t1 = time.perf_counter()
                if callable(blind) and callable(reads) and not reads(slot):
                    observation, done = blind(action)
                else:
                    observation, done = scene.step(action)
                episode.sim_time += time.perf_counter() - t1
                episode.steps += 1
                state = np.asarray(observation.get(STATE_KEY, ()), dtype=np.float64)
                if not np.all(np.isfinite(state)):
                    raise FloatingPointError(
                        f"simulator returned a non-finite state {state.tolist()}"
                    )
                episode.observation = observation
                timer.cancel()
                if done or episode.steps >= limits[slot]:
                    finish(slot, episode, bool(scene.success()), None)
                    free.append(slot)
            except (Exception, RolloutTimeout) as exc:
                timer.cancel()
                finish(slot, episode, False, _describe(exc))
                free.append(slot)
            finally:
                timer.cancel()
        tick += 1
    return [r for r in results if r is not None]


def run_rollout(
    scene: Scene,
    policy: Policy | BatchedPolicy,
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
        The policy (``reset()``, or ``reset_slot(0)`` for a batched one, before the first
        step).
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
    job = RolloutJob.of(position, seed)
    _check_horizon(scene.horizon if horizon is None else horizon)
    return run_rollouts([scene], policy, [job], horizon)[0]


def factory_key(factory: object, what: str = "factory") -> bytes:
    """The cache key of a zero-argument factory: its pickle (equal partials, equal keys).

    Raises
    ------
    PbsInputError
        If ``factory`` is not callable or cannot be pickled (a lambda, a local function).
    """
    if not callable(factory):
        raise PbsInputError(f"{what} must be a zero-argument callable, got {factory!r}")
    try:
        return pickle.dumps(factory, protocol=4)
    except Exception as exc:
        raise PbsInputError(
            f"{what} {factory!r} cannot be pickled ({type(exc).__name__}: {exc}); give a "
            "module-level function or class, or functools.partial of one, e.g. "
            'functools.partial(load_scene, "tabletop")'
        ) from None


class FactoryCache:
    """Scenes and policies built once per process from picklable zero-argument factories.

    Equal factories (same pickle: the same function or class, or ``functools.partial`` s of
    it with equal arguments) share their products across cells and tests. The plugin keeps
    one per worker process and closes it when the worker ends.

    Attributes
    ----------
    built : dict of str to int
        How many scenes and policies the factories made (``"scene"``, ``"policy"``).
    """

    def __init__(self) -> None:
        self._scenes: dict[bytes, list[Scene]] = {}
        self._policies: dict[bytes, Policy | BatchedPolicy] = {}
        self._per_slot: dict[bytes, PolicyPerSlot] = {}
        self._checked: set[tuple[int, int]] = set()
        self.built = {"scene": 0, "policy": 0}

    def scenes(self, factory: Callable[[], Scene], n: int) -> list[Scene]:
        """``n`` scenes from ``factory`` (made on first need, then reused)."""
        made = self._scenes.setdefault(factory_key(factory, "scene="), [])
        if len(made) < n:
            with long_lived_allocations():
                while len(made) < n:
                    made.append(factory())
                    self.built["scene"] += 1
        return made[:n]

    def policy(
        self, factory: Callable[[], Policy | BatchedPolicy], slots: int
    ) -> Policy | BatchedPolicy:
        """The policy from ``factory``; for a plain policy and ``slots > 1``, a
        :class:`~pytest_pbs.policies.base.PolicyPerSlot` making one more instance per slot."""
        key = factory_key(factory, "policy=")
        if key not in self._policies:
            with long_lived_allocations():
                self._policies[key] = factory()
            self.built["policy"] += 1
        policy = self._policies[key]
        if slots <= 1 or isinstance(policy, BatchedPolicy):
            return policy
        if key not in self._per_slot:
            self._per_slot[key] = PolicyPerSlot(factory, first=policy)  # type: ignore[arg-type]
        return self._per_slot[key]

    def check(self, policy: object, scene: Scene) -> None:
        """``policy.check_scene(scene)`` once per pair, where the policy has it (LeRobot
        policies compare their input keys and shapes with the scene's observations)."""
        pair = (id(policy), id(scene))
        check = getattr(policy, "check_scene", None)
        if pair in self._checked or not callable(check):
            return
        check(scene)
        self._checked.add(pair)

    def close(self) -> None:
        """Close every scene and policy that has ``close()``; the cache is empty afterwards."""
        everything: list[object] = [s for made in self._scenes.values() for s in made]
        everything += list(self._policies.values())
        everything += [p for per in self._per_slot.values() for p in per.policies.values()]
        for thing in {id(t): t for t in everything}.values():
            close = getattr(thing, "close", None)
            if callable(close):
                with contextlib.suppress(Exception):  # one failing must not keep others open
                    close()
        self._scenes.clear()
        self._policies.clear()
        self._per_slot.clear()
        self._checked.clear()
