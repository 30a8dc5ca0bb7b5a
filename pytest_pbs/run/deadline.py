"""A time limit on one rollout (``--pbs-rollout-timeout``): a hung rollout becomes an error.

A watchdog thread cannot stop a MuJoCo step or a policy call, and Python cannot kill a thread,
so the limit is a real-time interval timer (``signal.setitimer(ITIMER_REAL)``) whose ``SIGALRM``
handler raises :class:`RolloutTimeout` in the main thread, from inside whatever Python code the
rollout is running (a policy's ``select_action``, a socket wait, ``time.sleep``, the step loop).
:func:`pytest_pbs.run.rollout.run_rollout` turns it into an error outcome.

Limits (documented, not hidden):

- POSIX main thread only; elsewhere (Windows, a rollout run in another thread) the limit is not
  applied.
- A single C call that never returns to the interpreter (a deadlocked native extension) is not
  interrupted: the handler runs when control comes back to Python. System calls interrupted
  by the signal (``recv``, ``select``, ``sleep``) do come back. Such a worker can only be
  killed from outside; under pytest-xdist its cell then becomes "worker crashed" error outcomes.
- pytest-timeout's ``signal`` method also uses ``SIGALRM``: while a rollout runs this module
  owns the timer, and it re-arms the earlier timer with the time left when the rollout ends.
- :class:`RolloutTimeout` derives from ``BaseException`` so that a policy's ``except
  Exception`` retry loop does not swallow it.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = [
    "RolloutDeadline",
    "RolloutTimeout",
    "default_timeout",
    "rollout_deadline",
    "set_default_timeout",
]

_default: float | None = None


class RolloutTimeout(BaseException):
    """A rollout ran past ``--pbs-rollout-timeout`` seconds."""


def set_default_timeout(seconds: float | None) -> None:
    """Set the process-wide rollout time limit (the plugin sets ``--pbs-rollout-timeout``)."""
    global _default
    if seconds is not None and not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"rollout timeout must be a positive number of seconds, got {seconds!r}")
    _default = seconds


def default_timeout() -> float | None:
    """The process-wide rollout time limit in seconds (None: no limit)."""
    return _default


def _usable() -> bool:
    return hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()


class RolloutDeadline:
    """One rollout's timer: :meth:`start` arms it, :meth:`cancel` (idempotent) disarms it and
    gives ``SIGALRM`` back to whoever had it. Once :meth:`cancel` began, the handler no longer
    raises, so a timer that fires while the rollout is being wrapped up is harmless.

    Parameters
    ----------
    seconds
        The limit; default the process-wide one (:func:`set_default_timeout`).
    """

    def __init__(self, seconds: float | None = None) -> None:
        self.seconds = default_timeout() if seconds is None else seconds
        self._armed = False
        self._previous_handler: (
            Callable[[int, FrameType | None], object] | int | signal.Handlers | None
        ) = None
        self._previous_left = 0.0
        self._started = 0.0

    def _expired(self, signum: int, frame: FrameType | None) -> None:
        if self._armed:
            self._armed = False
            raise RolloutTimeout(
                f"rollout exceeded the time limit of {self.seconds:g} s (--pbs-rollout-timeout)"
            )

    def start(self) -> None:
        """Arm the timer (nothing happens without a limit or off the main thread)."""
        if self.seconds is None or not _usable():
            return
        self._previous_handler = signal.signal(signal.SIGALRM, self._expired)
        self._previous_left, _ = signal.setitimer(signal.ITIMER_REAL, self.seconds)
        self._started = time.monotonic()
        self._armed = True

    def cancel(self) -> None:
        """Disarm the timer and restore the earlier ``SIGALRM`` handler and timer."""
        if self._previous_handler is None:
            return
        self._armed = False
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, self._previous_handler)
        self._previous_handler = None
        if self._previous_left > 0:
            left = self._previous_left - (time.monotonic() - self._started)
            signal.setitimer(signal.ITIMER_REAL, max(left, 1e-3))


@contextmanager
def rollout_deadline(seconds: float | None = None) -> Iterator[None]:
    """Raise :class:`RolloutTimeout` in the body once ``seconds`` (default the process-wide
    limit) have passed: for rollouts written without :func:`pytest_pbs.run.rollout.run_rollout`."""
    deadline = RolloutDeadline(seconds)
    deadline.start()
    try:
        yield
    finally:
        deadline.cancel()
