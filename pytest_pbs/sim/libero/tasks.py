"""LIBERO's suites and tasks, read from the installed package without importing torch."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pytest_pbs.errors import PbsInputError
from pytest_pbs.sim.libero.config import import_libero
from pytest_pbs.sim.libero.init_states import load_init_states

__all__ = ["SUITE_MAX_STEPS", "LiberoTask", "libero_tasks", "resolve_task"]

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


@dataclass(frozen=True)
class LiberoTask:
    """One LIBERO task as a scene opens it: its id, name, instruction, BDDL file, init states
    and the init state in use (None: a new one per episode)."""

    task_id: int
    name: str
    instruction: str
    bddl: Path
    states: np.ndarray
    init_state: int | None


def resolve_task(suite: str, task_id: int, init_state: int | None) -> LiberoTask:
    """The task ``task_id`` of ``suite``, its files found in the installed LIBERO.

    Raises
    ------
    PbsInputError
        For a task id or init state out of range.
    """
    libero_pkg = import_libero()
    tasks = libero_tasks(suite)
    if isinstance(task_id, bool) or not isinstance(task_id, int):
        raise PbsInputError(f"LIBERO task_id must be an integer, got {task_id!r}")
    if not 0 <= task_id < len(tasks):
        raise PbsInputError(f"{suite} has tasks 0..{len(tasks) - 1}, got task_id={task_id}")
    name, instruction = tasks[task_id]
    init_dir = Path(libero_pkg.get_libero_path("init_states")) / suite
    states = load_init_states(init_dir / f"{name}.pruned_init")
    if init_state is not None and not 0 <= int(init_state) < len(states):
        raise PbsInputError(
            f"{suite} task {task_id} has init states 0..{len(states) - 1}, "
            f"got init_state={init_state}"
        )
    bddl = Path(libero_pkg.get_libero_path("bddl_files")) / suite / f"{name}.bddl"
    chosen = None if init_state is None else int(init_state)
    return LiberoTask(int(task_id), name, instruction, bddl, states, chosen)
