"""The batched lockstep runner: outcomes as one at a time, slots freed early, errors per slot."""

from __future__ import annotations

import json
from collections.abc import Mapping

import numpy as np
import pytest

from pytest_pbs.core.seeding import Position, cell_positions
from pytest_pbs.core.workspace import Grid
from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import (
    BatchedPolicy,
    EpisodeOutcome,
    PolicyPerSlot,
    SerialSlots,
    SlotErrors,
    as_batched,
)
from pytest_pbs.run.rollout import (
    RolloutJob,
    RolloutResult,
    rollout_jobs,
    run_rollout,
    run_rollouts,
)
from pytest_pbs.sim.base import STATE_KEY
from pytest_pbs.sim.expert import SceneExperts

pytestmark = pytest.mark.sim

OUTCOME = ("failed", "success", "steps", "error", "x", "y", "seed")


def reference_rollout(scene, policy, job: RolloutJob, horizon: int) -> tuple:  # type: ignore[no-untyped-def]
    """The unbatched loop, written out independently of the runner: reset, then step."""
    steps = 0
    try:
        observation = scene.reset(job.xy, job.seed)
        policy.reset()
        for _ in range(horizon):
            action = np.asarray(policy.select_action(observation), dtype=np.float64)
            if not np.all(np.isfinite(action)):
                raise FloatingPointError("non-finite action")
            observation, done = scene.step(action)
            steps += 1
            if done:
                break
        success = bool(scene.success())
    except Exception as exc:
        x, y = (None, None) if job.xy is None else job.xy
        return (False, False, steps, type(exc).__name__, x, y, job.seed)
    x, y = (None, None) if job.xy is None else job.xy
    return (not success, success, steps, None, x, y, job.seed)


def outcome(result: RolloutResult) -> tuple:  # type: ignore[type-arg]
    error = None if result.error is None else result.error.split(":")[0]
    return (result.failed, result.success, result.steps, error, result.x, result.y, result.seed)


@pytest.fixture(scope="module")
def scenes():  # type: ignore[no-untyped-def]
    from pytest_pbs.sim import load_scene

    pytest.importorskip("mujoco")
    made = [load_scene("tabletop", image_size=32) for _ in range(4)]
    yield made
    for scene in made:
        scene.close()


@pytest.fixture(scope="module")
def jobs(scenes):  # type: ignore[no-untyped-def]
    # Two cells of a 5 x 5 grid, K = 4 each: some near the target (the expert can fail there),
    # plus one placement on the robot base (rejected: an error outcome at reset).
    feasible = scenes[0].is_feasible
    grid = Grid(scenes[0].workspace, 5)
    positions = cell_positions(grid, 1, 2, 4, 7, feasible) + cell_positions(
        grid, 3, 4, 4, 7, feasible
    )
    base = scenes[0].layout.base_xy
    return [*rollout_jobs(positions), RolloutJob(base, 3), RolloutJob(None, 5)]


def test_b1_matches_the_unbatched_loop_rollout_by_rollout(scenes, jobs) -> None:  # type: ignore[no-untyped-def]
    scene = scenes[0]
    expected = [reference_rollout(scene, scene.expert(), job, scene.horizon) for job in jobs]
    got = run_rollouts([scene], scene.expert(), jobs)
    assert [outcome(r) for r in got] == expected
    assert got[-2].error is not None and got[-2].error.startswith("PlacementRejected")
    assert got[-1].x is None and got[-1].error is None


@pytest.mark.parametrize("batch", [2, 3, 4])
def test_any_b_gives_the_same_outcomes_as_b1(scenes, jobs, batch) -> None:  # type: ignore[no-untyped-def]
    one = run_rollouts(scenes[:1], SceneExperts(), jobs)
    many = run_rollouts(scenes[:batch], SceneExperts(), jobs)
    assert [outcome(r) for r in many] == [outcome(r) for r in one]
    # and the same again, in reverse job order: nothing depends on which slot a job got
    backwards = run_rollouts(scenes[:batch], SceneExperts(), jobs[::-1])
    assert [outcome(r) for r in backwards[::-1]] == [outcome(r) for r in one]


def test_run_rollout_is_the_one_slot_case(scenes) -> None:  # type: ignore[no-untyped-def]
    scene = scenes[0]
    single = run_rollout(scene, scene.expert(), Position(x=0.15, y=0.2, seed=4))
    (batched,) = run_rollouts([scene], scene.expert(), [RolloutJob((0.15, 0.2), 4)])
    assert outcome(single) == outcome(batched) and single.success


class SyntheticLockstepLog:
    """Test double: a batched idle policy that logs every call (tick, slots) and reset."""

    def __init__(self, fail_seed: int | None = None, fail_at: int = 3, period: int = 1) -> None:
        self.calls: list[tuple[int, ...]] = []
        self.resets: list[tuple[int, int]] = []  # (call index when reset, slot)
        self.steps: dict[int, int] = {}
        self.seed_of: dict[int, int] = {}
        self.ended: list[tuple[int, EpisodeOutcome]] = []
        self.fail_seed = fail_seed
        self.fail_at = fail_at
        self.sync_period = period

    def reset_slot(self, slot: int) -> None:
        self.resets.append((len(self.calls), slot))
        self.steps[slot] = 0

    def select_actions(self, observations: Mapping[int, dict]) -> dict[int, np.ndarray]:
        self.calls.append(tuple(sorted(observations)))
        actions, errors = {}, {}
        for slot, obs in observations.items():
            self.steps[slot] += 1
            if self.seed_of.get(slot) == self.fail_seed and self.steps[slot] == self.fail_at:
                errors[slot] = RuntimeError(f"slot {slot} gave up")
                continue
            actions[slot] = np.array([*obs[STATE_KEY][:3], -1.0])
        if errors:
            raise SlotErrors(errors, actions)
        return actions

    def end_slot(self, slot: int, outcome: EpisodeOutcome) -> None:
        self.ended.append((slot, outcome))


class SeedTrackingScenes:
    """Wraps scenes so the synthetic policy knows which seed runs in which slot."""

    def __init__(self, scenes, policy: SyntheticLockstepLog) -> None:  # type: ignore[no-untyped-def]
        self.wrapped = [_Tracked(scene, slot, policy) for slot, scene in enumerate(scenes)]


class _Tracked:
    def __init__(self, scene, slot: int, policy: SyntheticLockstepLog) -> None:  # type: ignore[no-untyped-def]
        self.scene, self.slot, self.policy = scene, slot, policy
        self.horizon = 10

    def reset(self, xy, seed):  # type: ignore[no-untyped-def]
        self.policy.seed_of[self.slot] = seed
        return self.scene.reset(xy, seed)

    def __getattr__(self, name: str):  # type: ignore[no-untyped-def]
        return getattr(self.scene, name)


def test_an_early_ending_rollout_frees_its_slot_for_the_next_job(scenes) -> None:  # type: ignore[no-untyped-def]
    policy = SyntheticLockstepLog(fail_seed=100, fail_at=3)
    tracked = SeedTrackingScenes(scenes[:2], policy).wrapped
    jobs = [RolloutJob((0.15, 0.2), seed) for seed in (100, 101, 102, 103)]
    results = run_rollouts(tracked, policy, jobs)  # type: ignore[arg-type]
    assert [r.steps for r in results] == [2, 10, 10, 10]  # the third call failed
    assert results[0].error == "RuntimeError: slot 0 gave up" and results[1].error is None
    # job 2 starts in slot 0 right after job 0 ended (call 3), not after slot 1's job 1
    assert policy.resets == [(0, 0), (0, 1), (3, 0), (10, 1)]
    assert len(policy.calls) == 20  # slot 1: 10 + 10; slot 0 finished at 3 + 10 calls
    assert [slot for slot, _ in policy.ended] == [0, 1, 0, 1]
    assert policy.ended[0][1] == EpisodeOutcome(False, 2, "RuntimeError: slot 0 gave up")
    assert all(o.error is None and not o.success and o.steps == 10 for _, o in policy.ended[1:])


def test_sync_period_starts_episodes_on_multiples(scenes) -> None:  # type: ignore[no-untyped-def]
    policy = SyntheticLockstepLog(fail_seed=100, fail_at=3, period=5)
    tracked = SeedTrackingScenes(scenes[:2], policy).wrapped
    jobs = [RolloutJob((0.15, 0.2), seed) for seed in (100, 101, 102)]
    results = run_rollouts(tracked, policy, jobs)  # type: ignore[arg-type]
    # slot 0 frees at tick 3 and waits for tick 5 to start job 2
    assert policy.resets == [(0, 0), (0, 1), (5, 0)]
    assert [r.steps for r in results] == [2, 10, 10]


def test_a_failing_batched_call_fails_only_the_slots_of_that_call(scenes) -> None:  # type: ignore[no-untyped-def]
    class SyntheticExploding:
        sync_period = 1

        def __init__(self) -> None:
            self.calls = 0

        def reset_slot(self, slot: int) -> None:
            pass

        def select_actions(self, observations):  # type: ignore[no-untyped-def]
            self.calls += 1
            if self.calls == 2:
                raise ValueError("forward pass failed")
            if self.calls == 4:
                return {}  # no action for anyone
            return {slot: np.array([*o[STATE_KEY][:3], -1.0]) for slot, o in observations.items()}

    jobs = [RolloutJob((0.15, 0.2), s) for s in range(4)]
    results = run_rollouts(scenes[:2], SyntheticExploding(), jobs, horizon=5)
    assert [r.error for r in results[:2]] == ["ValueError: forward pass failed"] * 2
    assert all(r.steps == 1 for r in results[:2])
    assert results[2].error is not None and "returned no action for slot 0" in results[2].error
    assert results[3].error is not None and "slot 1" in results[3].error


def test_nan_action_in_one_slot_leaves_the_others_alone(scenes) -> None:  # type: ignore[no-untyped-def]
    class SyntheticNanInSlotOne:
        def reset_slot(self, slot: int) -> None:
            pass

        def select_actions(self, observations):  # type: ignore[no-untyped-def]
            return {
                slot: np.array([np.nan] * 4) if slot == 1 else np.array([*o[STATE_KEY][:3], -1.0])
                for slot, o in observations.items()
            }

    results = run_rollouts(
        scenes[:2], SyntheticNanInSlotOne(), [RolloutJob(None, 0)] * 2, horizon=4
    )
    assert results[0].error is None and results[0].steps == 4 and results[0].failed
    assert results[1].error is not None and "non-finite action" in results[1].error


def test_plain_policies_run_one_slot_at_a_time_or_one_instance_per_slot(scenes, jobs) -> None:  # type: ignore[no-untyped-def]
    scene = scenes[0]
    serial = as_batched(scene.expert())
    assert isinstance(serial, SerialSlots) and serial.max_slots == 1
    made: list[object] = []

    def factory():  # type: ignore[no-untyped-def]
        made.append(object())
        return scene.expert()  # every instance reads scene 0: fine at B = 1 only

    per_slot = as_batched(scene.expert(), factory=factory)
    assert isinstance(per_slot, PolicyPerSlot) and isinstance(per_slot, BatchedPolicy)
    results = run_rollouts(scenes[:1], serial, jobs[:3])
    assert [outcome(r) for r in results] == [
        outcome(r) for r in run_rollouts([scene], per_slot, jobs[:3])
    ]
    assert made == []  # slot 0 uses the instance given
    with pytest.raises(TypeError, match="is not a policy"):
        as_batched(object())  # type: ignore[arg-type]


def test_end_episode_reaches_a_plain_policy(scenes) -> None:  # type: ignore[no-untyped-def]
    class SyntheticIdleWithHook:
        def __init__(self) -> None:
            self.outcomes: list[EpisodeOutcome] = []

        def reset(self) -> None:
            pass

        def select_action(self, observation):  # type: ignore[no-untyped-def]
            return np.array([*observation[STATE_KEY][:3], -1.0])

        def end_episode(self, outcome: EpisodeOutcome) -> None:
            self.outcomes.append(outcome)

    policy = SyntheticIdleWithHook()
    run_rollouts(scenes[:1], policy, [RolloutJob(None, 0), RolloutJob(None, 1)], horizon=3)
    assert policy.outcomes == [EpisodeOutcome(False, 3, None)] * 2


def test_bad_arguments_raise(scenes) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(PbsInputError, match="at least one scene"):
        run_rollouts([], SceneExperts(), [RolloutJob(None, 0)])
    with pytest.raises(PbsInputError, match="RolloutJob"):
        run_rollouts(scenes[:1], SceneExperts(), [(0.1, 0.2)])  # type: ignore[list-item]
    with pytest.raises(PbsInputError, match="horizon"):
        run_rollouts(scenes[:1], SceneExperts(), [RolloutJob(None, 0)], horizon=0)
    assert run_rollouts(scenes[:1], SceneExperts(), []) == []


class SyntheticClosable:
    """Test double: counts instances and closes."""

    made = 0

    def __init__(self, tag: str = "a") -> None:
        SyntheticClosable.made += 1
        self.tag = tag
        self.closed = False

    def close(self) -> None:
        self.closed = True

    def reset(self) -> None:
        pass

    def select_action(self, observation):  # type: ignore[no-untyped-def]
        return np.zeros(1)


def test_factory_cache_shares_equal_factories_and_closes_everything() -> None:
    from functools import partial

    from pytest_pbs.run.rollout import FactoryCache, factory_key

    cache = FactoryCache()
    first = cache.scenes(partial(SyntheticClosable, "a"), 2)
    again = cache.scenes(partial(SyntheticClosable, "a"), 3)  # a new but equal partial
    assert again[:2] == first and len(again) == 3 and cache.built["scene"] == 3
    other = cache.scenes(partial(SyntheticClosable, "b"), 1)
    assert other[0] not in again
    plain = cache.policy(SyntheticClosable, 1)
    per_slot = cache.policy(SyntheticClosable, 3)
    assert isinstance(per_slot, PolicyPerSlot) and per_slot.policies[0] is plain
    assert cache.policy(SyntheticClosable, 1) is plain and cache.built["policy"] == 1
    per_slot.reset_slot(2)  # makes slot 2's own instance
    made = [*again, *other, plain, per_slot.policies[2]]
    cache.close()
    assert all(thing.closed for thing in made)  # type: ignore[attr-defined]
    with pytest.raises(PbsInputError, match="cannot be pickled"):
        factory_key(lambda: None, "scene=")
    with pytest.raises(PbsInputError, match="zero-argument callable"):
        factory_key(3, "policy=")


def test_end_episode_reaches_a_batched_policy_without_end_slot(scenes) -> None:  # type: ignore[no-untyped-def]
    class SyntheticBatchedWithEpisodeHook:
        def __init__(self) -> None:
            self.outcomes: list[EpisodeOutcome] = []

        def reset_slot(self, slot: int) -> None:
            pass

        def select_actions(self, observations):  # type: ignore[no-untyped-def]
            return {s: np.array([*o[STATE_KEY][:3], -1.0]) for s, o in observations.items()}

        def end_episode(self, outcome: EpisodeOutcome) -> None:
            self.outcomes.append(outcome)

    policy = SyntheticBatchedWithEpisodeHook()
    run_rollouts(scenes[:2], policy, [RolloutJob(None, s) for s in range(3)], horizon=2)
    assert policy.outcomes == [EpisodeOutcome(False, 2, None)] * 3


def test_factory_cache_builds_with_the_collector_paused_and_freezes_once() -> None:
    # A fresh interpreter: freezing the suite's own process would keep its garbage for good.
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent(
        """
        import gc
        import json
        from functools import partial

        from pytest_pbs.run.rollout import FactoryCache

        seen = []

        class SyntheticPolicy:
            def __init__(self):
                seen.append(gc.isenabled())
                self.cycle = [self]  # a long-lived cycle, as torch's modules have

        def synthetic_scene(tag):
            seen.append(gc.isenabled())
            return tag

        before = gc.get_freeze_count()
        cache = FactoryCache()
        cache.policy(SyntheticPolicy, 1)
        after_policy = gc.get_freeze_count()
        cache.scenes(partial(synthetic_scene, "a"), 2)
        after_scenes = gc.get_freeze_count()
        gc.disable()  # a caller's own choice is kept
        cache.scenes(partial(synthetic_scene, "b"), 1)
        kept_disabled = not gc.isenabled()
        gc.enable()
        frozen_once = after_policy > before and after_scenes == after_policy
        print(json.dumps({"seen": seen, "frozen_once": frozen_once, "kept": kept_disabled}))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True
    ).stdout
    assert json.loads(out) == {"seen": [False] * 4, "frozen_once": True, "kept": True}
