"""Policies: the minimal interface every rollout talks to, and adapters.

``load_policy`` (any LeRobot checkpoint or LoRA adapter folder) and ``RemotePolicy`` (an openpi
websocket server) are imported on first use, so ``import pytest_pbs.policies`` stays light.
"""

from __future__ import annotations

from typing import Any

from pytest_pbs.policies.base import Observation, Policy

__all__ = ["LeRobotPolicy", "Observation", "Policy", "RemotePolicy", "load_policy"]

_LAZY = {
    "load_policy": "pytest_pbs.policies.lerobot_policy",
    "LeRobotPolicy": "pytest_pbs.policies.lerobot_policy",
    "RemotePolicy": "pytest_pbs.policies.remote",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'pytest_pbs.policies' has no attribute {name!r}")
