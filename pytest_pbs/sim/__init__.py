"""Scenes: the :class:`Scene` protocol and a registry of backends, imported lazily.

``load_scene("tabletop")`` (the native MuJoCo default), ``load_scene("robosuite-lift")`` and
``load_scene("libero", suite=..., task_id=..., distractor=...)`` import mujoco / robosuite /
LIBERO only when called.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from typing import Any

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.sim.base import (
    Observation,
    PlacementRejected,
    Scene,
    SimulationError,
    image_key,
)

__all__ = [
    "SCENES",
    "Observation",
    "PlacementRejected",
    "Scene",
    "SimulationError",
    "image_key",
    "load_scene",
]

# Offscreen rendering needs a headless GL backend, chosen when mujoco is first imported; set the
# default here too, so that importing this package before mujoco is enough.
os.environ.setdefault("MUJOCO_GL", "egl")

#: Registry: scene name -> (module, class name, third-party modules it needs).
SCENES: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "tabletop": ("pytest_pbs.sim.tabletop", "TabletopScene", ("mujoco",)),
    "robosuite-lift": (
        "pytest_pbs.sim.robosuite_lift",
        "RobosuiteLiftScene",
        ("mujoco", "robosuite"),
    ),
    # LIBERO (robosuite 1.4.0) lives in its own venv (`make setup-libero`); the backend itself
    # raises the error that says so.
    "libero": ("pytest_pbs.sim.libero", "LiberoScene", ()),
}


def load_scene(name: str, **kwargs: Any) -> Scene:
    """Build the scene registered as ``name``.

    Parameters
    ----------
    name
        One of :data:`SCENES` (``"tabletop"``, ``"robosuite-lift"``).
    **kwargs
        Passed to the scene's constructor.

    Raises
    ------
    PbsInputError
        If ``name`` is not a registered scene.
    PbsMissingExtraError
        If the simulator the scene needs is not installed (extra ``sim``).
    """
    if name not in SCENES:
        valid = ", ".join(sorted(SCENES))
        raise PbsInputError(f"unknown scene {name!r}; valid scenes: {valid}")
    module_name, class_name, needs = SCENES[name]
    for dependency in needs:
        if importlib.util.find_spec(dependency) is None:
            raise PbsMissingExtraError(dependency, extra="sim")
    preload_llvm_users()
    module = importlib.import_module(module_name)
    scene: Scene = getattr(module, class_name)(**kwargs)
    return scene


def preload_llvm_users() -> None:
    """Import triton (when installed) before the first offscreen GL context exists.

    Mesa's software EGL renderer and triton each bring an LLVM; once EGL has rendered, importing
    triton crashes the process with a segmentation fault. Loaded in this order both work. ACT's
    own load no longer imports triton (``torch._dynamo``, which ``torchvision.ops`` pulled in,
    stays off its path: :mod:`pytest_pbs.policies.lean_imports`), but other policies' code
    (``torch.compile``, transformers) may. About 0.08 s with bytecode cached, paid once per
    process and only where torch's triton is installed.
    """
    if os.environ.get("MUJOCO_GL", "egl") == "egl" and importlib.util.find_spec("triton"):
        importlib.import_module("triton")
