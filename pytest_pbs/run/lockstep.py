"""The lockstep slot loop behind :func:`~pytest_pbs.run.rollout.run_rollouts`.

B scenes are stepped together, one *slot* each; the policy is asked once per tick for every
running slot, and a slot whose rollout ended takes the next job. What the runner may ask of
the policy and the scenes (:class:`Capabilities`) is looked up once, before the first tick;
:class:`SlotLoop` then only runs jobs.

The rollout's seed reaches the policy. Each rollout resets its scene with its seed and its
policy slot with ``reset_slot(slot, seed)`` (a plain policy: ``reset(seed=seed)``) where the
policy takes one; a policy whose reset takes no seed is reset as before. With one slot
(B = 1, or a plain policy run one slot at a time) the process's global generators are seeded
from the rollout's seed too, before the scene's reset (:func:`seed_global_generators`:
Python's ``random``, numpy's legacy global ``np.random`` and, when torch is imported,
``torch.manual_seed``), so a policy that samples from them gives the same rollout from the
same seed in any process, whatever ran before it. With several slots the global generators
are shared by the slots and cannot be seeded per rollout: a batched policy that samples must
draw each slot's noise from a generator of its own seeded in ``reset_slot(slot, seed)``, and
the outcomes of one that samples from the global generators depend on its batch mates.
"""

from __future__ import annotations

import random
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar, TypeVarTuple

import numpy as np

from pytest_pbs.core.interfaces import (
    STATE_KEY,
    BatchedPolicy,
    EpisodeOutcome,
    Observation,
    Scene,
    SlotErrors,
    accepts_seed,
)
from pytest_pbs.run.deadline import RolloutDeadline, RolloutTimeout, default_timeout
from pytest_pbs.run.jobs import RolloutJob, RolloutResult, describe_error

__all__ = ["Capabilities", "SlotLoop", "seed_global_generators"]

T = TypeVar("T")
Ts = TypeVarTuple("Ts")
#: ``step_without_images(action)`` of a scene: the step without rendering its cameras.
BlindStep = Callable[[np.ndarray], tuple[Observation, bool]]


#: Mixed into the rollout seed for the global generators' seeds (not the seed itself, which the
#: scene and the policy are reset with: their streams stay apart from these).
_GLOBALS_KEY = 0x676C6F62


def seed_global_generators(seed: int) -> None:
    """Seed Python's, numpy's global and (when imported) torch's generators from ``seed``.

    Each gets its own 32-bit seed derived through :class:`numpy.random.SeedSequence`; torch is
    never imported here.
    """
    python, legacy, torch_seed = (
        int(v) for v in np.random.SeedSequence([seed % (1 << 64), _GLOBALS_KEY]).generate_state(3)
    )
    random.seed(python)
    np.random.seed(legacy)  # noqa: NPY002 - the global generator a policy may sample from
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(torch_seed)


def _positive_int(value: object) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 1 else None


@dataclass(frozen=True)
class Capabilities:
    """The optional members of a batched policy and its scenes, looked up once.

    Attributes
    ----------
    reset_takes_seed : bool
        ``reset_slot`` takes ``seed=`` (the rollout's seed is passed on).
    end_slot : callable or None
        ``end_slot(slot, outcome)``; a policy with only ``end_episode(outcome)`` is told every
        outcome through it, slot aside.
    bind_scene : callable or None
        ``bind_scene(slot, scene)``, called once per slot before its first episode.
    sync_period : int
        Episodes start only on ticks that are multiples of it (1 when the policy has none).
    max_slots : int or None
        The policy's cap on B.
    reads_next_observation : callable or None
        ``reads_next_observation(slot)``: False when the next call will not look at that
        slot's observation.
    blind_steps : tuple
        Each scene's ``step_without_images`` (None where it has none).
    """

    reset_takes_seed: bool = False
    end_slot: Callable[[int, EpisodeOutcome], None] | None = None
    bind_scene: Callable[[int, Scene], None] | None = None
    sync_period: int = 1
    max_slots: int | None = None
    reads_next_observation: Callable[[int], bool] | None = None
    blind_steps: tuple[BlindStep | None, ...] = ()

    @classmethod
    def of(cls, policy: BatchedPolicy, scenes: Sequence[Scene]) -> Capabilities:
        """What ``policy`` and ``scenes`` offer beyond the protocols' required members."""
        end_slot = _callable(policy, "end_slot")
        end_episode = _callable(policy, "end_episode")
        if end_slot is None and end_episode is not None:

            def end_slot(slot: int, outcome: EpisodeOutcome) -> None:
                end_episode(outcome)

        return cls(
            reset_takes_seed=accepts_seed(policy.reset_slot),
            end_slot=end_slot,
            bind_scene=_callable(policy, "bind_scene"),
            sync_period=_positive_int(getattr(policy, "sync_period", 1)) or 1,
            max_slots=_positive_int(getattr(policy, "max_slots", None)),
            reads_next_observation=_callable(policy, "reads_next_observation"),
            blind_steps=tuple(_callable(scene, "step_without_images") for scene in scenes),
        )

    def step_of(self, slot: int, scene: Scene) -> Callable[[np.ndarray], tuple[Observation, bool]]:
        """The step to take in ``slot``: without images where the policy will not read them.

        Frames nobody looks at are not drawn; the physics is the same either way, so the
        outcomes are too.
        """
        blind = self.blind_steps[slot]
        reads = self.reads_next_observation
        if blind is not None and reads is not None and not reads(slot):
            return blind
        return scene.step


def _callable(owner: object, name: str) -> Any:
    member = getattr(owner, name, None)
    return member if callable(member) else None


@dataclass
class _Episode:
    """A rollout running in one slot (mutable bookkeeping of the loop)."""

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


def _guarded(
    timer: RolloutDeadline, call: Callable[[*Ts], T], *args: *Ts
) -> tuple[T | None, BaseException | None]:
    """``(call(*args), None)`` under ``timer``, or ``(None, exception)``: nothing escapes."""
    try:
        timer.start()
        value = call(*args)
        timer.cancel()
    except (Exception, RolloutTimeout) as exc:
        timer.cancel()
        return None, exc
    finally:
        timer.cancel()
    return value, None


class SlotLoop:
    """Runs ``jobs`` in ``len(scenes)`` slots stepped in lockstep (see ``run_rollouts``).

    Parameters
    ----------
    scenes
        One scene per slot (validated by the caller).
    policy
        The policy behind the batched interface.
    jobs
        The rollouts, in result order.
    limits
        Each slot's maximum control steps.
    on_result
        Called with ``(job index, result)`` as each rollout ends (the cell journals it then);
        what it raises ends the run.
    """

    def __init__(
        self,
        scenes: Sequence[Scene],
        policy: BatchedPolicy,
        jobs: Sequence[RolloutJob],
        limits: Sequence[int],
        on_result: Callable[[int, RolloutResult], None] | None = None,
    ) -> None:
        self.policy = policy
        self.on_result = on_result
        self.capabilities = Capabilities.of(policy, scenes)
        cap = self.capabilities.max_slots or len(jobs)
        self.n_slots = min(len(scenes), len(jobs), cap)
        self.scenes = list(scenes)
        self.jobs = list(jobs)
        self.limits = list(limits)
        self.results: list[RolloutResult | None] = [None] * len(jobs)
        self.pending = deque(range(len(jobs)))
        self.active: dict[int, _Episode] = {}
        self.free = list(range(self.n_slots))
        # --pbs-rollout-timeout: each blocking call gets what is left of its rollouts' time
        self.limit_s = default_timeout()
        # one slot: nothing else draws from the global generators while a rollout runs
        self.seeds_globals = self.n_slots == 1

    def run(self) -> list[RolloutResult]:
        """Run every job; one result per job, in job order."""
        if self.n_slots == 0:
            return []
        bind = self.capabilities.bind_scene
        if bind is not None:
            for slot in range(self.n_slots):
                bind(slot, self.scenes[slot])
        # Episodes start only on ticks that are multiples of the policy's chunk length, so
        # that the slots of a chunking policy run out of actions on the same ticks and share
        # one forward pass; a freed slot waits at most period - 1 ticks (and costs nothing).
        period = self.capabilities.sync_period
        tick = 0
        while True:
            if not self.active:
                tick = 0
            if self.free and self.pending and tick % period == 0:
                for slot in sorted(self.free):
                    if self._start(slot):
                        self.free.remove(slot)
            if not self.active:
                break
            self._tick()
            tick += 1
        return [r for r in self.results if r is not None]

    def _deadline(self, *episodes: _Episode) -> RolloutDeadline:
        if self.limit_s is None:
            return RolloutDeadline(None)
        now = time.perf_counter()
        left = min(self.limit_s - (now - e.start) for e in episodes)
        return RolloutDeadline(max(left, 1e-3))

    def _start(self, slot: int) -> bool:
        """Start the next pending job in ``slot``; False when none is left."""
        scene = self.scenes[slot]
        while self.pending:
            index = self.pending.popleft()
            job = self.jobs[index]
            episode = _Episode(index, job, time.perf_counter(), _render_total(scene))
            _, error = _guarded(self._deadline(episode), self._reset, slot, episode)
            if error is not None:
                self._finish(slot, episode, False, describe_error(error))
                continue
            self.active[slot] = episode
            return True
        return False

    def _reset(self, slot: int, episode: _Episode) -> None:
        """Reset the slot's scene and the policy's slot for ``episode``."""
        job = episode.job
        if self.seeds_globals:
            seed_global_generators(job.seed)
        t0 = time.perf_counter()
        episode.observation = self.scenes[slot].reset(job.xy, job.seed)
        t1 = time.perf_counter()
        episode.sim_time += t1 - t0
        if self.capabilities.reset_takes_seed:
            self.policy.reset_slot(slot, seed=job.seed)
        else:
            self.policy.reset_slot(slot)
        episode.policy_time += time.perf_counter() - t1

    def _tick(self) -> None:
        """One policy call for every running slot, then one step of each."""
        slots = sorted(self.active)
        t0 = time.perf_counter()
        actions, errors = self._select(slots)
        share = (time.perf_counter() - t0) / len(slots)
        for slot in slots:
            episode = self.active[slot]
            episode.policy_time += share
            if slot in errors:
                self._end(slot, episode, False, errors[slot])
                continue
            timer = self._deadline(episode)
            ended, error = _guarded(timer, self._advance, slot, episode, actions)
            if error is not None:
                self._end(slot, episode, False, describe_error(error))
            elif ended is not None:
                self._end(slot, episode, ended, None)

    def _select(self, slots: list[int]) -> tuple[Mapping[int, np.ndarray], dict[int, str]]:
        """The policy's actions for ``slots`` and the error text of each slot that failed."""
        observations = {slot: self.active[slot].observation for slot in slots}
        timer = self._deadline(*(self.active[slot] for slot in slots))
        actions, error = _guarded(timer, self.policy.select_actions, observations)
        if isinstance(error, SlotErrors):
            return error.actions, {slot: describe_error(e) for slot, e in error.errors.items()}
        if error is not None:  # a hung or failed call fails every slot it served
            return {}, dict.fromkeys(slots, describe_error(error))
        assert actions is not None
        return actions, {}

    def _advance(
        self, slot: int, episode: _Episode, actions: Mapping[int, np.ndarray]
    ) -> bool | None:
        """Step ``slot`` with its action: its success once the rollout ended, else None.

        Raises
        ------
        Exception
            A missing or non-finite action, a non-finite state, whatever the scene raised.
        """
        if slot not in actions:
            raise KeyError(f"the batched policy returned no action for slot {slot}")
        action = np.asarray(actions[slot], dtype=np.float64)
        if not np.all(np.isfinite(action)):
            raise FloatingPointError(
                f"policy returned a non-finite action {action.reshape(-1).tolist()}"
            )
        scene = self.scenes[slot]
        step = self.capabilities.step_of(slot, scene)
        t1 = time.perf_counter()
        observation, done = step(action)
        episode.sim_time += time.perf_counter() - t1
        episode.steps += 1
        state = np.asarray(observation.get(STATE_KEY, ()), dtype=np.float64)
        if not np.all(np.isfinite(state)):
            raise FloatingPointError(f"simulator returned a non-finite state {state.tolist()}")
        episode.observation = observation
        if done or episode.steps >= self.limits[slot]:
            return bool(scene.success())
        return None

    def _end(self, slot: int, episode: _Episode, success: bool, error: str | None) -> None:
        """``episode`` ended: record it and free its slot."""
        self._finish(slot, episode, success, error)
        self.free.append(slot)

    def _finish(self, slot: int, episode: _Episode, success: bool, error: str | None) -> None:
        self.active.pop(slot, None)
        end_slot = self.capabilities.end_slot
        if end_slot is not None:
            try:
                end_slot(slot, EpisodeOutcome(success and error is None, episode.steps, error))
            except Exception as exc:  # a failing hook fails its rollout, not the others
                error = error or f"{describe_error(exc)} (raised by the policy's end_slot)"
        render_after = _render_total(self.scenes[slot])
        render_time = None
        if episode.render_before is not None and render_after is not None:
            render_time = render_after - episode.render_before
        xy = episode.job.xy
        result = self.results[episode.index] = RolloutResult(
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
        if self.on_result is not None:
            self.on_result(episode.index, result)
