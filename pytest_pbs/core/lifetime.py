"""What a pytest-pbs process does about the objects that live as long as it does.

A policy's first load (torch, its model code, the weights) and a batch of scenes leave about
a million Python objects alive until the process ends. Python's cyclic garbage collector
walks every tracked object at each full collection, so without care a process pays for them
twice: while they are built (a full collection each time the tracked objects have grown by a
quarter, five during the bundled ACT checkpoint's load) and at its exit (the interpreter's last
collections). Both helpers here take those walks away; neither frees or keeps anything
differently.

- :func:`long_lived_allocations`: build inside it (the rollout workers' scenes and policies,
  ``pytest-pbs serve``'s policy) with the collector paused, and freeze the process's objects
  once after the first build, so later collections walk only what came after it.
- :func:`skip_collections_at_exit`: every pytest-pbs process registers it once, an ``atexit``
  hook that freezes what is alive at the end instead of collecting it.

Both act once per process.
"""

from __future__ import annotations

import atexit
import contextlib
import gc
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = ["long_lived_allocations", "skip_collections_at_exit"]


@dataclass
class _Done:
    """What this process has done already (each at most once)."""

    frozen_after_first_build: bool = False
    exit_hook_registered: bool = False


_STATE = _Done()


@contextlib.contextmanager
def long_lived_allocations() -> Iterator[None]:
    """Build what lives as long as the process without the cyclic collector walking it.

    Inside this block the collector is paused (a caller's own ``gc.disable()`` is kept after
    it). On leaving the first such block of a process, every object alive is frozen
    (:func:`gc.freeze`), so later collections walk only what was allocated after it (the
    rollouts' or the requests' objects). Once per process: a test session that builds policies
    in many in-process runs freezes only what was alive at the first.

    On this machine ``import torch`` plus the bundled checkpoint's load took 2.63-2.75 s with
    the collector on and 2.23-2.39 s inside this block; a full collection after it 0 instead of
    80-90 ms.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if not _STATE.frozen_after_first_build:
            gc.freeze()
            _STATE.frozen_after_first_build = True
        if was_enabled:
            gc.enable()


def skip_collections_at_exit() -> None:
    """At interpreter exit, skip the garbage collections over every object alive then.

    A process that has imported torch spends about 0.3 s of its exit in the interpreter's
    final collections, walking objects that are about to be freed with the process anyway.
    ``gc.freeze()`` in an ``atexit`` hook moves them out of the collector's reach just before
    that: the exit hooks registered after this one (the scenes' GL contexts, mujoco's EGL)
    still run first, and only the process's end is affected. Registered once per process.
    """
    if not _STATE.exit_hook_registered:
        atexit.register(gc.freeze)
        _STATE.exit_hook_registered = True
