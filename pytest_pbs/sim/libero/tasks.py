"""LIBERO's suites and tasks, read from the installed package without importing torch."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

from pytest_pbs.errors import PbsInputError
from pytest_pbs.sim.libero.config import import_libero

__all__ = ["SUITE_MAX_STEPS", "libero_tasks"]

#: Episode length LIBERO's evaluations use per suite (openpi's ``examples/libero/main.py``).
SUITE_MAX_STEPS: dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}


def _task_map(libero_pkg: Any) -> dict[str, list[str]]:
    # ``libero.libero.benchmark`` imports torch (only to load init states): read its task
    # list from the file directly instead.
    path = Path(libero_pkg.__file__).parent / "benchmark" / "libero_suite_task_map.py"
    spec = importlib.util.spec_from_file_location("_pbs_libero_task_map", path)
    if spec is None or spec.loader is None:
        raise PbsInputError(f"LIBERO's task map is missing at {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return dict(module.libero_task_map)


def _language(task_name: str) -> str:
    # As LIBERO's benchmark does (grab_language_from_filename): LIBERO-90/10 names carry a
    # "<SCENE>_" prefix.
    if task_name[:1].isupper():
        start = task_name.find("SCENE") + (8 if "SCENE10" in task_name else 7)
        return " ".join(task_name[start:].split("_"))
    return " ".join(task_name.split("_"))


def libero_tasks(suite: str) -> list[tuple[str, str]]:
    """``(task name, instruction)`` of every task of ``suite``, in LIBERO's order (task ids).

    Raises
    ------
    PbsInputError
        If ``suite`` is not a LIBERO suite.
    """
    tasks = _task_map(import_libero())
    if suite not in tasks or suite not in SUITE_MAX_STEPS:
        valid = ", ".join(sorted(SUITE_MAX_STEPS))
        raise PbsInputError(f"unknown LIBERO suite {suite!r}; valid suites: {valid}")
    return [(name, _language(name)) for name in tasks[suite]]
