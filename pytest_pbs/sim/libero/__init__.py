"""LIBERO backend: any suite and task, one of the task's own non-target objects as the distractor.

Needs the LIBERO environment (``make setup-libero`` builds ``.venv-libero/``); nothing here
imports LIBERO until a scene is built. Importing this package points ``LIBERO_CONFIG_PATH`` at
the venv's own ``libero-config/`` (unless it is set), so that LIBERO, imported later by anyone,
never reads or writes ``~/.libero``, and pins torch's CPU kernels to AVX2
(``ATEN_CPU_CAPABILITY``, unless it is set), so that a rollout is the same on AVX-512 and AVX2
hosts.

Modules: :mod:`~pytest_pbs.sim.libero.config` (config file and assets, the import of LIBERO),
:mod:`~pytest_pbs.sim.libero.tasks` (suites, tasks, instructions),
:mod:`~pytest_pbs.sim.libero.init_states` (official init states, without torch),
:mod:`~pytest_pbs.sim.libero.placement` (collision boxes, footprints, contacts),
:mod:`~pytest_pbs.sim.libero.camera` (top view, state orientation) and
:mod:`~pytest_pbs.sim.libero.scene` (:class:`LiberoScene`, the :class:`~pytest_pbs.sim.Scene`).
"""

from __future__ import annotations

from pytest_pbs.sim.libero.camera import quat_to_axis_angle
from pytest_pbs.sim.libero.config import (
    ensure_libero_config,
    pin_torch_cpu_kernels,
    point_libero_at_venv,
)
from pytest_pbs.sim.libero.init_states import load_init_states
from pytest_pbs.sim.libero.scene import LiberoScene
from pytest_pbs.sim.libero.tasks import SUITE_MAX_STEPS, libero_tasks

__all__ = [
    "SUITE_MAX_STEPS",
    "LiberoScene",
    "ensure_libero_config",
    "libero_tasks",
    "load_init_states",
    "pin_torch_cpu_kernels",
    "point_libero_at_venv",
    "quat_to_axis_angle",
]

point_libero_at_venv()
pin_torch_cpu_kernels()
