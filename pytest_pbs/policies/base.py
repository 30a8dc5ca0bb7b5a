"""The minimal policy interface every rollout talks to.

Any LeRobot ``PreTrainedPolicy`` fits through a thin adapter (``reset()`` and
``select_action(batch)`` already exist there; the adapter only converts numpy <-> torch).
"""

from __future__ import annotations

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
