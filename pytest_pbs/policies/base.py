"""The minimal policy interface every rollout talks to.

Any LeRobot ``PreTrainedPolicy`` fits through a thin adapter (``reset()`` and
``select_action(batch)`` already exist there; the adapter only converts numpy <-> torch).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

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
