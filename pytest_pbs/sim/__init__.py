"""Scenes: the :class:`Scene` protocol, the backends, and the registry that names them.

``load_scene("tabletop")`` (the native MuJoCo default), ``load_scene("robosuite-lift")``,
``load_scene("libero", suite=..., task_id=..., distractor=...)``, a user's scene registered
under the ``pytest_pbs.scenes`` entry-point group, or ``load_scene("mypkg.scenes:MyTable")``
(:mod:`pytest_pbs.sim.registry`) import mujoco / robosuite / LIBERO / the user's module only
when called.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from typing import Any

from pytest_pbs.sim.base import (
    Observation,
    PlacementRejected,
    Scene,
    SimulationError,
    image_key,
)
from pytest_pbs.sim.registry import (
    ENTRY_POINT_GROUP,
    SCENES,
    SceneEntry,
    register_scene,
    registered_scenes,
    resolve_scene,
    scene_spec,
)

__all__ = [
    "ENTRY_POINT_GROUP",
    "SCENES",
    "Observation",
    "PlacementRejected",
    "Scene",
    "SceneEntry",
    "SimulationError",
    "image_key",
    "load_scene",
    "register_scene",
    "registered_scenes",
    "resolve_scene",
    "scene_spec",
]

# Offscreen rendering needs a headless GL backend, chosen when mujoco is first imported; set the
# default here too, so that importing this package before mujoco is enough.
os.environ.setdefault("MUJOCO_GL", "egl")


def load_scene(name: str, **kwargs: Any) -> Scene:
    """Build the scene registered as ``name`` (or addressed as ``"module:Class"``).

    Parameters
    ----------
    name
        A name of :data:`SCENES` (``"tabletop"``, ``"robosuite-lift"``, ``"libero"``, or one
        a distribution registers under the ``pytest_pbs.scenes`` entry-point group, or one
        :func:`register_scene` added), or ``"module:Class"``.
    **kwargs
        Passed to the scene's constructor.

    Raises
    ------
    PbsInputError
        If ``name`` is not a known scene.
    PbsMissingExtraError
        If the simulator the scene needs is not installed (extra ``sim`` for the tabletop,
        ``robosuite`` for robosuite-lift).
    """
    constructor = resolve_scene(name)
    preload_llvm_users()
    scene: Scene = constructor(**kwargs)  # type: ignore[assignment]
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
