"""The policy interfaces every rollout talks to: one episode at a time, or many in lockstep.

Any LeRobot ``PreTrainedPolicy`` fits through a thin adapter (``reset()`` and
``select_action(batch)`` already exist there; the adapter only converts numpy <-> torch).

:class:`Policy` answers one observation at a time. :class:`BatchedPolicy` answers the
observations of B rollouts stepped in lockstep (one *slot* each) in one call, which is what
makes a policy on a GPU pay: one forward pass costs about the same for one observation as for
sixteen. :func:`as_batched` gives any policy the batched interface.

A rollout's seed reaches the policy through ``reset(seed=...)`` / ``reset_slot(slot, seed)``;
:func:`reset_policy` and :func:`reset_policy_slot` call a policy written without the seed
argument (one that does not sample) the old way.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from pytest_pbs.core.interfaces import (
    BatchedPolicy,
    EpisodeHooks,
    EpisodeOutcome,
    Observation,
    Policy,
    SlotErrors,
    select_each,
)

__all__ = [
    "BatchedPolicy",
    "EpisodeHooks",
    "EpisodeOutcome",
    "Observation",
    "Policy",
    "PolicyPerSlot",
    "SerialSlots",
    "SlotErrors",
    "as_batched",
    "reset_policy",
    "reset_policy_slot",
    "select_each",
    "takes_seed",
]


@functools.lru_cache(maxsize=256)
def _function_takes_seed(function: Callable[..., Any]) -> bool:
    try:
        parameters = inspect.signature(function).parameters.values()
    except (TypeError, ValueError):  # a builtin without a signature
        return False
    return any(p.name == "seed" or p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters)


def takes_seed(method: Callable[..., Any]) -> bool:
    """Whether ``method`` (a policy's ``reset`` or ``reset_slot``) accepts ``seed=``."""
    return _function_takes_seed(getattr(method, "__func__", method))


def reset_policy(policy: Any, seed: int | None) -> None:
    """``policy.reset(seed=seed)``, or ``policy.reset()`` where it takes no seed."""
    if seed is not None and takes_seed(policy.reset):
        policy.reset(seed=seed)
    else:
        policy.reset()


def reset_policy_slot(policy: Any, slot: int, seed: int | None) -> None:
    """``policy.reset_slot(slot, seed=seed)``, or ``policy.reset_slot(slot)`` where it takes no
    seed."""
    if seed is not None and takes_seed(policy.reset_slot):
        policy.reset_slot(slot, seed=seed)
    else:
        policy.reset_slot(slot)


def _end_episode(policy: object, outcome: EpisodeOutcome) -> None:
    hook = getattr(policy, "end_episode", None)
    if callable(hook):
        hook(outcome)


class SerialSlots:
    """One plain :class:`Policy` behind the batched interface, one slot at a time.

    A plain policy keeps the state of a single episode, so it cannot interleave episodes:
    ``max_slots`` is 1 and the runner steps its rollouts one after another, exactly as an
    unbatched loop does. Give :class:`PolicyPerSlot` a factory to run B copies in lockstep.

    Parameters
    ----------
    policy
        The wrapped policy.
    """

    max_slots = 1

    def __init__(self, policy: Policy) -> None:
        self.policy = policy

    def __repr__(self) -> str:
        return f"SerialSlots({self.policy!r})"

    def reset_slot(self, slot: int, seed: int | None = None) -> None:
        """Reset the wrapped policy (with ``seed`` where it takes one) for the episode
        starting in ``slot``."""
        reset_policy(self.policy, seed)

    def select_actions(self, observations: Mapping[int, Observation]) -> dict[int, np.ndarray]:
        """The wrapped policy's action for each (in practice: the one) slot."""
        return select_each({slot: self.policy for slot in observations}, observations)

    def end_slot(self, slot: int, outcome: EpisodeOutcome) -> None:
        """Pass the outcome on to the wrapped policy's ``end_episode``, if it has one."""
        _end_episode(self.policy, outcome)


class PolicyPerSlot:
    """B instances of a plain :class:`Policy`, one per slot, made by ``factory`` on first use.

    Each slot's episode runs on its own instance, so the actions are those of B independent
    unbatched loops; the runner still steps the scenes in lockstep, but the policy is called
    once per slot (no batched forward pass).

    Parameters
    ----------
    factory
        Zero-argument callable returning a fresh policy.
    first
        An instance already made, used for slot 0.
    """

    def __init__(self, factory: Callable[[], Policy], first: Policy | None = None) -> None:
        self.factory = factory
        self.policies: dict[int, Policy] = {} if first is None else {0: first}

    def __repr__(self) -> str:
        return f"PolicyPerSlot({self.factory!r}, {len(self.policies)} made)"

    def _policy(self, slot: int) -> Policy:
        if slot not in self.policies:
            self.policies[slot] = self.factory()
        return self.policies[slot]

    def reset_slot(self, slot: int, seed: int | None = None) -> None:
        """Reset (making it first if needed) the slot's own instance, with ``seed`` where it
        takes one."""
        reset_policy(self._policy(slot), seed)

    def select_actions(self, observations: Mapping[int, Observation]) -> dict[int, np.ndarray]:
        """Each slot's instance answers its own observation."""
        return select_each({slot: self._policy(slot) for slot in observations}, observations)

    def end_slot(self, slot: int, outcome: EpisodeOutcome) -> None:
        """Pass the outcome on to the slot's instance's ``end_episode``, if it has one."""
        _end_episode(self._policy(slot), outcome)


def as_batched(
    policy: Policy | BatchedPolicy, factory: Callable[[], Policy] | None = None
) -> BatchedPolicy:
    """``policy`` behind the :class:`BatchedPolicy` interface.

    Parameters
    ----------
    policy
        A batched policy (returned as it is) or a plain one.
    factory
        For a plain policy: makes one more instance per slot beyond the first
        (:class:`PolicyPerSlot`, ``policy`` in slot 0); without it the slots run one
        after another (:class:`SerialSlots`).

    Raises
    ------
    TypeError
        If ``policy`` has neither interface.
    """
    if isinstance(policy, BatchedPolicy):
        return policy
    if not isinstance(policy, Policy):
        raise TypeError(
            f"{policy!r} is not a policy: it needs reset() and select_action(observation), or "
            "reset_slot(slot) and select_actions(observations)"
        )
    if factory is not None:
        return PolicyPerSlot(factory, first=policy)
    return SerialSlots(policy)
