"""The module paths of release 0.1 that moved, kept importable for one release.

``pytest_pbs.rollout``, ``pytest_pbs.cell``, ``pytest_pbs.session``... moved into the rooms
named after where their code runs (``run/``, ``results/``, ``mitigation/``, ``core/``); the
remote-policy transports and codecs into ``policies/remote/``. An
import of an old path returns the module at its new path, the same object (so attributes,
``isinstance`` and patching behave as before). The aliases go in the next release: import
the new paths.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from types import ModuleType

#: old path -> new path (submodules of a moved package follow it: ``executors.ray_executor``).
MOVED: dict[str, str] = {
    "pytest_pbs.cell": "pytest_pbs.run.cell",
    "pytest_pbs.rollout": "pytest_pbs.run.rollout",
    "pytest_pbs.journal": "pytest_pbs.run.journal",
    "pytest_pbs.deadline": "pytest_pbs.run.deadline",
    "pytest_pbs.executors": "pytest_pbs.run.executors",
    "pytest_pbs.session": "pytest_pbs.results.session",
    "pytest_pbs.evaluation": "pytest_pbs.results.evaluation",
    "pytest_pbs.emit": "pytest_pbs.results.emit",
    "pytest_pbs.stages": "pytest_pbs.results.stages",
    "pytest_pbs.store": "pytest_pbs.results.store",
    "pytest_pbs.early_stop": "pytest_pbs.results.early_stop",
    "pytest_pbs.datasets": "pytest_pbs.mitigation.datasets",
    "pytest_pbs.lifetime": "pytest_pbs.core.lifetime",
    "pytest_pbs.policies.transport": "pytest_pbs.policies.remote.transport",
    "pytest_pbs.policies.oft": "pytest_pbs.policies.remote.oft",
    "pytest_pbs.policies.vla_eval": "pytest_pbs.policies.remote.vla_eval",
    "pytest_pbs.policies.openpi_io": "pytest_pbs.policies.remote.openpi_wire",
    "pytest_pbs.policies.codecs": "pytest_pbs.policies.remote.codecs",
}


def new_path(old: str) -> str | None:
    """The module path ``old`` moved to, or None when it did not move."""
    for before, after in MOVED.items():
        if old == before or old.startswith(before + "."):
            return after + old[len(before) :]
    return None


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, target: str) -> None:
        self.target = target

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        return importlib.import_module(self.target)

    def exec_module(self, module: ModuleType) -> None:
        """The module at the new path is already executed."""


class _MovedFinder(importlib.abc.MetaPathFinder):
    def find_spec(
        self, fullname: str, path: object = None, target: object = None
    ) -> importlib.machinery.ModuleSpec | None:
        moved = new_path(fullname)
        if moved is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(moved))


def install() -> None:
    """Make the old paths importable (once per process; ``pytest_pbs/__init__`` calls it)."""
    if not any(isinstance(finder, _MovedFinder) for finder in sys.meta_path):
        # first: a moved package's submodule would otherwise be found again under its old
        # name through the package's __path__ (two module objects for one file)
        sys.meta_path.insert(0, _MovedFinder())
