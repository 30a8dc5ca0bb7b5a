"""The policy interfaces every rollout talks to: one episode at a time, or many in lockstep.

Every LeRobot ``PreTrainedPolicy`` fits through a thin adapter (``reset()`` and
``select_action(batch)`` already exist there; the adapter only converts numpy <-> torch).

:class:`Policy` answers one observation at a time. :class:`BatchedPolicy` answers the
observations of B rollouts stepped in lockstep (one *slot* each) in one call, which is what
makes a policy on a GPU pay: one forward pass costs about the same for one observation as for
sixteen. :func:`as_batched` gives any policy the batched interface.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from pytest_pbs.core.interfaces import (
    BatchedPolicy,
    EpisodeHooks,
    EpisodeOutcome,
    Observation,
    Policy,
    SlotErrors,
    accepts_seed,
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
    "select_each",
]


def _reset(policy: Policy, seed: int | None, takes_seed: bool) -> None:
    if takes_seed:
        policy.reset(seed=seed)
    else:
        policy.reset()  # a policy that does not sample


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
        self._takes_seed = accepts_seed(policy.reset)

    def __repr__(self) -> str:
        return f"SerialSlots({self.policy!r})"

    def reset_slot(self, slot: int, seed: int | None = None) -> None:
        """Reset the wrapped policy for the episode starting in ``slot`` (with ``seed``
        where its ``reset`` takes one)."""
        _reset(self.policy, seed, self._takes_seed)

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
        self._takes_seed: dict[int, bool] = {}

    def __repr__(self) -> str:
        return f"PolicyPerSlot({self.factory!r}, {len(self.policies)} made)"

    def _policy(self, slot: int) -> Policy:
        if slot not in self.policies:
            self.policies[slot] = self.factory()
        return self.policies[slot]

    def reset_slot(self, slot: int, seed: int | None = None) -> None:
        """Reset (making it first if needed) the slot's own instance, with ``seed`` where its
        ``reset`` takes one."""
        policy = self._policy(slot)
        if slot not in self._takes_seed:
            self._takes_seed[slot] = accepts_seed(policy.reset)
        _reset(policy, seed, self._takes_seed[slot])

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
