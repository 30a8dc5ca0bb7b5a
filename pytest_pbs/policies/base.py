"""The policy interfaces every rollout talks to: one episode at a time, or many in lockstep.

Any LeRobot ``PreTrainedPolicy`` fits through a thin adapter (``reset()`` and
``select_action(batch)`` already exist there; the adapter only converts numpy <-> torch).

:class:`Policy` answers one observation at a time. :class:`BatchedPolicy` answers the
observations of B rollouts stepped in lockstep (one *slot* each) in one call, which is what
makes a policy on a GPU pay: one forward pass costs about the same for one observation as for
sixteen. :func:`as_batched` gives any policy the batched interface.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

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

#: An observation dictionary, LeRobot-style keys (see :mod:`pytest_pbs.sim.base`).
Observation = dict[str, Any]


@runtime_checkable
class Policy(Protocol):
    """A closed-loop controller: observation in, one action out.

    Methods
    -------
    reset()
        Clear any internal state (action queues, recurrent state) before a new episode.
    select_action(observation)
        The next action as a 1-D float array in the scene's action format.
    """

    def reset(self) -> None:
        """Prepare for a new episode."""
        ...

    def select_action(self, observation: Observation) -> np.ndarray:
        """Return the next action for ``observation``."""
        ...


@dataclass(frozen=True)
class EpisodeOutcome:
    """How an episode ended, as handed to ``end_episode`` / ``end_slot`` hooks.

    Attributes
    ----------
    success : bool
        The scene reported success.
    steps : int
        Control steps taken.
    error : str or None
        ``"<ExceptionType>: <message>"`` for an error outcome, else ``None``.
    """

    success: bool
    steps: int
    error: str | None = None


@runtime_checkable
class EpisodeHooks(Protocol):
    """Optional on any policy: told how each episode ended.

    Remote protocols that keep an episode on the server (vla-eval's ``episode_end``) implement
    it; the rollout runner calls it after the last step when the policy has it.
    """

    def end_episode(self, outcome: EpisodeOutcome) -> None:
        """The episode started by the last ``reset()`` ended with ``outcome``."""
        ...


@runtime_checkable
class BatchedPolicy(Protocol):
    """B rollouts in lockstep, one slot each.

    Methods
    -------
    reset_slot(slot)
        A new episode starts in ``slot``: forget that slot's state (action queue, history).
    select_actions(observations)
        One action per slot of ``observations`` (slot -> observation), as slot -> 1-D array.
        Only slots whose episode is running are passed; each slot's answer must depend on
        that slot's observations only (never on which other slots share the call).

    A policy may also define ``end_slot(slot, outcome)`` (called with an
    :class:`EpisodeOutcome` when a slot's episode ends), ``bind_scene(slot, scene)`` (called
    once per slot before its first episode, for policies that read privileged scene state),
    ``max_slots`` (an int capping B, or None) and ``sync_period`` (an int: the runner starts
    episodes only on lockstep ticks that are multiples of it, so that a chunking policy's
    slots need a new chunk on the same ticks; a freed slot then waits at most
    ``sync_period - 1`` ticks) and ``reads_next_observation(slot)`` (False when the next
    call will answer that slot without looking at its observation, e.g. from a chunk's
    queue: the runner then steps a scene that has ``step_without_images`` with it, so the
    frame is never rendered). A policy that can tell which slots failed
    raises :class:`SlotErrors`; any other exception fails every slot of the call.
    """

    def reset_slot(self, slot: int) -> None:
        """A new episode starts in ``slot``."""
        ...

    def select_actions(self, observations: Mapping[int, Observation]) -> dict[int, np.ndarray]:
        """Return one action per slot of ``observations``."""
        ...


class SlotErrors(Exception):
    """Some slots of a batched call failed; the others have their actions.

    Parameters
    ----------
    errors
        Slot -> the exception that slot's observation raised.
    actions
        Slot -> action, for the slots that succeeded.
    """

    def __init__(
        self, errors: Mapping[int, BaseException], actions: Mapping[int, np.ndarray]
    ) -> None:
        self.errors = dict(errors)
        self.actions = dict(actions)
        first = next(iter(self.errors.items()), None)
        detail = "" if first is None else f" (slot {first[0]}: {first[1]})"
        super().__init__(f"{len(self.errors)} slot(s) failed{detail}")


def select_each(
    policies: Mapping[int, Policy], observations: Mapping[int, Observation]
) -> dict[int, np.ndarray]:
    """Ask each slot's own policy for its action; raise :class:`SlotErrors` if any failed.

    Parameters
    ----------
    policies
        Slot -> the plain policy running that slot's episode.
    observations
        Slot -> observation.
    """
    actions: dict[int, np.ndarray] = {}
    errors: dict[int, BaseException] = {}
    for slot, observation in observations.items():
        try:
            actions[slot] = policies[slot].select_action(observation)
        except Exception as exc:
            errors[slot] = exc
    if errors:
        raise SlotErrors(errors, actions)
    return actions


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

    def reset_slot(self, slot: int) -> None:
        """Reset the wrapped policy for the episode starting in ``slot``."""
        self.policy.reset()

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

    def reset_slot(self, slot: int) -> None:
        """Reset (making it first if needed) the slot's own instance."""
        self._policy(slot).reset()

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
