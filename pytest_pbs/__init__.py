"""pytest-pbs: find and fix positional blind spots of robot manipulation policies.

The public API. What a pbs test touches is imported eagerly (it is light); the simulator and
policy entry points resolve on first use, so ``import pytest_pbs`` never loads mujoco or torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pytest_pbs import _moved
from pytest_pbs.core.interfaces import BatchedPolicy, Observation, Policy, Scene
from pytest_pbs.core.seeding import Position
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.options import PbsSettings
from pytest_pbs.run.cell import PbsCell

if TYPE_CHECKING:  # pragma: no cover
    from pytest_pbs.policies import open_policy
    from pytest_pbs.policies.lerobot_policy import load_policy
    from pytest_pbs.run.rollout import RolloutResult, run_rollout
    from pytest_pbs.sim import load_scene

__version__ = "0.1.0"

_moved.install()  # the module paths of 0.1 that moved (pytest_pbs._moved)

__all__ = [
    "BatchedPolicy",
    "Observation",
    "PbsCell",
    "PbsInputError",
    "PbsMissingExtraError",
    "PbsSettings",
    "Policy",
    "Position",
    "RolloutResult",
    "Scene",
    "Workspace",
    "__version__",
    "load_policy",
    "load_scene",
    "open_policy",
    "run_rollout",
]

_LAZY = {
    "RolloutResult": "pytest_pbs.run.rollout",
    "run_rollout": "pytest_pbs.run.rollout",
    "load_scene": "pytest_pbs.sim",
    "load_policy": "pytest_pbs.policies.lerobot_policy",
    "open_policy": "pytest_pbs.policies",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'pytest_pbs' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(module), name)
