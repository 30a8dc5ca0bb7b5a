"""Policies: the minimal interface every rollout talks to, and adapters.

``open_policy(spec)`` is the one entry point the examples' ``--pbs-policy`` uses: a LeRobot
checkpoint folder, or the address of a policy server (openpi ``ws://``, ``vla-eval://``,
OpenVLA-OFT ``http://.../act``). ``load_policy`` (any LeRobot checkpoint or LoRA adapter
folder) and ``RemotePolicy`` are imported on first use, so ``import pytest_pbs.policies``
stays light.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pytest_pbs.core.interfaces import BatchedPolicy, Policy, Scene
    from pytest_pbs.policies.remote import RemotePolicy

from pytest_pbs.policies.base import EpisodeHooks, EpisodeOutcome, Observation, Policy

__all__ = [
    "EpisodeHooks",
    "EpisodeOutcome",
    "LeRobotPolicy",
    "Observation",
    "Policy",
    "RemotePolicy",
    "load_policy",
    "open_policy",
]

_LAZY = {
    "load_policy": "pytest_pbs.policies.lerobot",
    "LeRobotPolicy": "pytest_pbs.policies.lerobot",
    "RemotePolicy": "pytest_pbs.policies.remote",
}

#: Address prefixes that name a policy server rather than a checkpoint folder.
SERVER_SCHEMES = ("ws://", "wss://", "vla-eval://", "http://", "https://")


def open_policy(
    spec: str | os.PathLike[str],
    scene: Any = None,
    device: str = "cpu",
    num_threads: int | None = None,
    **remote: Any,
) -> Policy | BatchedPolicy:
    """The policy ``spec`` names, ready for rollouts in ``scene``.

    Parameters
    ----------
    spec
        ``PATH`` (a LeRobot checkpoint or LoRA adapter folder, loaded here),
        ``ws://HOST:PORT`` (an openpi server: pi0, pi0.5, ``pytest-pbs serve``),
        ``vla-eval://HOST:PORT`` (a vla-eval model server) or ``http://HOST:PORT/act``
        (an OpenVLA-OFT server).
    scene
        The scene the policy will act in, or a zero-argument factory of it (built here and
        closed again, so that a policy factory stays picklable): a checkpoint is checked against
        it; for openpi the observation mapping takes its cameras
        (:meth:`LiberoObservationMapping.for_scene`) and the action length its ``action_dim``.
    device, num_threads
        For a checkpoint: torch device and threads.
    **remote
        For a server: keyword arguments of :class:`~pytest_pbs.policies.remote.RemotePolicy`
        (``mapping``, ``replan_steps``, ``timeout``, ...).

    Returns
    -------
    Policy
        A ``LeRobotPolicy`` or a ``RemotePolicy`` (close the latter when done).

    Raises
    ------
    PbsInputError
        If ``spec`` is a malformed address or not a checkpoint folder.
    """
    if scene is not None and callable(scene) and not hasattr(scene, "reset"):
        built = scene()
        try:
            return open_policy(spec, built, device, num_threads, **remote)
        finally:
            built.close()
    text = os.fspath(spec)
    if "://" in text and not text.startswith(SERVER_SCHEMES) and not os.path.exists(text):
        from pytest_pbs.errors import PbsInputError

        raise PbsInputError(
            f"--pbs-policy {text!r}: unknown scheme; expected a LeRobot checkpoint folder, "
            "ws://HOST:PORT (openpi), vla-eval://HOST:PORT or http://HOST:PORT/act (OpenVLA-OFT)"
        )
    if text.startswith(SERVER_SCHEMES):
        return _open_remote(text, scene, remote)
    from pytest_pbs.policies.lerobot import load_policy

    return load_policy(text, device=device, scene=scene, num_threads=num_threads)


def _open_remote(address: str, scene: Scene | None, remote: dict[str, Any]) -> RemotePolicy:
    """A :class:`RemotePolicy` for ``address``, its mapping and action length from ``scene``."""
    from pytest_pbs.policies.remote import LiberoObservationMapping, RemotePolicy

    if scene is not None:
        if address.startswith(("ws://", "wss://")):
            remote.setdefault("mapping", LiberoObservationMapping.for_scene(scene))
        if getattr(scene, "action_dim", None) is not None:
            remote.setdefault("action_dim", int(scene.action_dim))
    return RemotePolicy(address, **remote)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'pytest_pbs.policies' has no attribute {name!r}")
