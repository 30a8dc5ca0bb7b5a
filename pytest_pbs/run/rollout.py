"""Run rollouts: a policy in scenes from distractor positions and seeds, errors isolated.

:func:`run_rollouts` steps B scenes in lockstep (one *slot* each) and asks the policy once
per control step for every running slot (:class:`~pytest_pbs.policies.base.BatchedPolicy`);
a rollout that ends frees its slot for the next job. :func:`run_rollout` is the one-rollout
case (one scene, one slot).

Each rollout's outcome depends only on its own position and seed: the scene is reset with
that seed, the policy's slot is reset with it (where its reset takes a seed; at B = 1 the
global generators are seeded from it too: :mod:`pytest_pbs.run.lockstep`), and a batched
policy answers each slot from that slot's observations alone. Which slot a job runs in, and
which jobs share a call, changes nothing but floating-point rounding in a batched forward
pass.

An exception in the policy or the simulator, a non-finite action or state, or a rejected
placement is an *error* outcome: recorded with its message, excluded from the statistics,
shown in the report, and never raised to the caller. Errors are isolated per slot.
"""

from __future__ import annotations

import contextlib
import pickle
from collections.abc import Callable, Sequence

from pytest_pbs.core.lifetime import long_lived_allocations
from pytest_pbs.core.seeding import Position
from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import BatchedPolicy, Policy, PolicyPerSlot, as_batched
from pytest_pbs.run.jobs import RolloutJob, RolloutResult, rollout_jobs
from pytest_pbs.run.lockstep import SlotLoop
from pytest_pbs.sim.base import Scene

__all__ = [
    "FactoryCache",
    "RolloutJob",
    "RolloutResult",
    "factory_key",
    "rollout_jobs",
    "run_rollout",
    "run_rollouts",
]


def _check_horizon(limit: object) -> int:
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise PbsInputError(f"rollout horizon must be an integer >= 1, got {limit!r}")
    return limit


def run_rollouts(
    scenes: Sequence[Scene],
    policy: Policy | BatchedPolicy,
    jobs: Sequence[RolloutJob],
    horizon: int | None = None,
    *,
    on_result: Callable[[int, RolloutResult], None] | None = None,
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
    on_result
        Called with ``(index into jobs, result)`` as each rollout ends, before the others
        finish (``pbs_cell.run`` journals each rollout so); an exception it raises ends the
        run and reaches the caller.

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
    return SlotLoop(scenes, as_batched(policy), jobs, limits, on_result).run()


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
        If ``factory`` is a built scene or policy, is not callable, or cannot be pickled (a
        lambda, a local function); the message says what to give instead.
    """
    built = _built_object_advice(factory, what)
    if built is not None:
        raise PbsInputError(built)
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


def _built_object_advice(factory: object, what: str) -> str | None:
    """How to fix a scene or policy given built where ``run()`` takes a factory (else None)."""
    import functools
    import inspect

    if isinstance(factory, (type, functools.partial)) or inspect.isroutine(factory):
        return None
    if any(hasattr(factory, name) for name in ("select_action", "select_actions", "reset_slot")):
        kind, example = "policy", "functools.partial(load_policy, PATH)"
    elif all(hasattr(factory, name) for name in ("reset", "step", "success")):
        kind, example = "scene", 'functools.partial(load_scene, "tabletop")'
    else:
        return None
    name = type(factory).__name__
    return (
        f"{what} got a built {kind} (a {name} object), but run() takes a factory: each worker "
        f"process builds its own {kind} from it once and reuses it for every cell. Give the "
        f"class ({what}{name}, if it takes no arguments), a functools.partial of what builds "
        f"it ({what}{example}), or keep your object and run the rollouts yourself: "
        "for position in pbs_cell.positions: ... pbs_cell.record(position, failed=...)"
    )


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
