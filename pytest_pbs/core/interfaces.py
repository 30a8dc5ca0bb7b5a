"""The interfaces between the rooms: what a scene and a policy are to the rollout runner.

A scene (:class:`Scene`) is a task with one movable distractor; a policy (:class:`Policy`, or
:class:`BatchedPolicy` for B rollouts in lockstep) maps observations to actions. Both are
``typing.Protocol`` classes: anything with the members fits, no base class needed. The
simulator backends (``pytest_pbs.sim``) and the policy adapters (``pytest_pbs.policies``)
implement them; the rollout runner (``pytest_pbs.run``) and the plugin only talk to these.

Observations follow LeRobot's naming so that a LeRobot policy reads them as they are:

``"observation.state"``
    1-D ``float32`` proprioception (never the object positions).
``"observation.images.<camera>"``
    ``uint8`` array ``H x W x 3`` for every camera in :attr:`Scene.camera_names`.
``"task"``
    The task instruction (a ``str``).

Coordinates are in the scene's world frame, in metres; ``(x, y)`` is a position on the table.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError

__all__ = [
    "STATE_KEY",
    "TASK_KEY",
    "BatchedPolicy",
    "EpisodeHooks",
    "EpisodeOutcome",
    "Observation",
    "PlacementRejected",
    "Policy",
    "Scene",
    "SimulationError",
    "SlotErrors",
    "accepts_seed",
    "image_key",
    "select_each",
]

#: An observation dictionary, LeRobot-style keys (see :mod:`pytest_pbs.sim.base`).
Observation = dict[str, Any]


@runtime_checkable
class Policy(Protocol):
    """A closed-loop controller: observation in, one action out.

    Methods
    -------
    reset(seed=None)
        Clear any internal state (action queues, recurrent state) before a new episode. The
        runner passes the rollout's seed: a policy that samples seeds its own generator
        from it, so that the same seed gives the same rollout in any process. A policy that
        does not sample may define ``reset(self)`` without it (the runner then calls
        ``reset()``).
    select_action(observation)
        The next action as a 1-D float array in the scene's action format.
    """

    def reset(self, seed: int | None = None) -> None:
        """Prepare for a new episode (``seed``: the rollout's seed, for a sampling policy)."""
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
    reset_slot(slot, seed=None)
        A new episode starts in ``slot``: forget that slot's state (action queue, history).
        ``seed`` is the rollout's seed: a policy that samples draws each slot's noise from a
        generator of that slot seeded with it, so that a slot's draws depend neither on its
        batch mates nor on B. A policy that does not sample may leave ``seed`` out.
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

    def reset_slot(self, slot: int, seed: int | None = None) -> None:
        """A new episode starts in ``slot`` (``seed``: the rollout's seed)."""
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


def accepts_seed(method: Callable[..., object]) -> bool:
    """Whether ``method`` (a policy's ``reset`` or ``reset_slot``) takes ``seed=``.

    True for a parameter named ``seed`` or ``**kwargs``; a signature that cannot be read (a
    C function) counts as not taking it, so such a policy is reset as before.
    """
    try:
        parameters = inspect.signature(method).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(
        p.kind is inspect.Parameter.VAR_KEYWORD
        or (p.name == "seed" and p.kind is not inspect.Parameter.POSITIONAL_ONLY)
        for p in parameters
    )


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


#: Key of the proprioceptive state in an observation.
STATE_KEY = "observation.state"
#: Key of the task instruction in an observation.
TASK_KEY = "task"


def image_key(camera: str) -> str:
    """The observation key of camera ``camera``'s image, ``"observation.images.<camera>"``."""
    return f"observation.images.{camera}"


class PlacementRejected(PbsInputError):
    """The distractor did not stay where it was put (it slid, tipped or landed on an object).

    Raised by :meth:`Scene.reset`; the rollout runner records it as an error outcome.
    """


class SimulationError(RuntimeError):
    """The simulator reached an invalid state (non-finite values, unstable contacts).

    Raised by :meth:`Scene.step`; the rollout runner records it as an error outcome.
    """


@runtime_checkable
class Scene(Protocol):
    """A manipulation task with one movable, task-irrelevant distractor object.

    Attributes
    ----------
    name : str
        Registry name of the scene (``"tabletop"``, ``"robosuite-lift"``).
    instruction : str
        The task instruction given to the policy (also ``observation["task"]``).
    workspace : Workspace
        The distractor workspace Omega (world frame, metres). Not every point of it is feasible:
        see :meth:`is_feasible`.
    horizon : int
        Default maximum number of control steps of a rollout.
    camera_names : tuple of str
        Cameras rendered into every observation as ``observation.images.<camera>``.
    action_dim : int
        Length of the action vector :meth:`step` expects.
    control_hz : float
        Control steps per simulated second.
    """

    name: str
    instruction: str
    workspace: Workspace
    horizon: int
    camera_names: tuple[str, ...]
    action_dim: int
    control_hz: float

    def is_feasible(self, x: float, y: float) -> bool:
        """Whether the distractor may be placed at ``(x, y)``: deterministic, seed-independent."""
        ...

    def reset(self, distractor_xy: tuple[float, float] | None, seed: int) -> Observation:
        """Start an episode with the distractor at ``distractor_xy`` (``None``: removed).

        Raises
        ------
        PlacementRejected
            If the distractor did not stay where it was placed after settling.
        """
        ...

    def step(self, action: np.ndarray) -> tuple[Observation, bool]:
        """Apply one control step; return the new observation and whether the episode ended.

        A scene may also define ``step_without_images(action)``: the same step with an
        observation without camera images, which the rollout runner uses for the steps whose
        observation the policy will not read (``reads_next_observation``).
        """
        ...

    def success(self) -> bool:
        """Whether the task is accomplished in the current state."""
        ...

    def top_view(self, size: int = 512) -> np.ndarray:
        """A ``uint8`` ``size x size x 3`` image of the table seen from above.

        Image right is +x and image up is +y; :meth:`top_view_extent` gives the world rectangle
        it covers, so ``imshow(img, extent=scene.top_view_extent())`` puts world coordinates on
        the axes.
        """
        ...

    def top_view_extent(self) -> tuple[float, float, float, float]:
        """World rectangle ``(xmin, xmax, ymin, ymax)`` covered by :meth:`top_view`."""
        ...

    def world_to_top_view_pixels(self, x: float, y: float, size: int = 512) -> tuple[float, float]:
        """Pixel coordinates ``(column, row)`` of world point ``(x, y)`` in :meth:`top_view`."""
        ...

    def expert(self) -> Policy:
        """A fresh scripted expert for this scene (uses privileged simulator state)."""
        ...

    def close(self) -> None:
        """Release renderers and simulator resources."""
        ...
