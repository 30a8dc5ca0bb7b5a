"""Where on the table does moving one of the task's own objects make the policy fail? (LIBERO)

CPU (here): ``.venv-libero/bin/python -m pytest examples/libero -n 2 --pbs-grid=3 --pbs-k=2``.
GPU with an openpi server: see README.md. Written with pytest-pbs's public API only.
"""

from __future__ import annotations

import os
from functools import cache, partial
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from libero_example import settings  # type: ignore[import-not-found]

from pytest_pbs import PbsCell
from pytest_pbs.errors import PbsMissingExtraError
from pytest_pbs.sim import load_scene
from pytest_pbs.sim.libero import ensure_libero_config

# Before anything imports LIBERO (not ``pytest.importorskip("libero.libero")``): LIBERO reads
# its config when imported, and this keeps it in the venv instead of ~/.libero.
try:
    ensure_libero_config()
except PbsMissingExtraError as exc:
    if os.environ.get("PBS_REQUIRE_ALL", "") not in ("", "0"):
        raise  # make test-libero: a missing LIBERO is a failure, not a skip
    pytest.skip(f"LIBERO lives in its own venv: make setup-libero ({exc})", allow_module_level=True)

#: The LIBERO task every rollout runs in: a picklable factory, built once per worker.
SCENE = partial(load_scene, "libero", **settings())


@cache
def _feasibility_scene() -> Any:
    # A camera-less copy of the task: placement checks need the init state only.
    return load_scene("libero", **{**settings(), "cameras": ()})


def libero_feasible(x: float, y: float) -> bool:
    """Whether the task admits the distractor at ``(x, y)``."""
    return bool(_feasibility_scene().is_feasible(x, y))


WORKSPACE = _feasibility_scene().workspace


@pytest.mark.pbs(
    workspace=(WORKSPACE.xmin, WORKSPACE.xmax, WORKSPACE.ymin, WORKSPACE.ymax),
    feasible=libero_feasible,
)
def test_libero_policy_has_no_blind_spot(pbs_cell: PbsCell, policy_factory: Any) -> None:
    """One rollout per seeded distractor position of this cell; the task's own success check.

    The plugin runs and records them (and removes the distractor in ``--pbs-control`` items).
    """
    pbs_cell.run(scene=SCENE, policy=policy_factory)
