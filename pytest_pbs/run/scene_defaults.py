"""What ``pbs_cell.run`` takes from the scene it builds: the workspace and feasibility test
the marker left out, and the scene factory called with a test's factor levels.

A marker without ``workspace=`` (or ``feasible=``) gets the scene's own ``workspace`` (and
``is_feasible``) when :meth:`PbsCell.run <pytest_pbs.run.cell.PbsCell.run>` builds the scene;
an argument the marker gives always wins. :data:`SCENE_DEFAULTS` remembers the completed
settings in this process, so a cell made later (an executor plans every cell of a test when
its first item runs) starts from them.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import weakref
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError, PbsUsageError
from pytest_pbs.options import PbsSettings

if TYPE_CHECKING:
    from pytest_pbs.core.interfaces import Scene

__all__ = ["SCENE_DEFAULTS", "SceneDefaults", "completed_from_scene", "levelled"]


def completed_from_scene(settings: PbsSettings, scene: Scene, where: str) -> PbsSettings:
    """``settings`` with what the marker left out (``settings.from_scene``) from ``scene``.

    Raises
    ------
    PbsInputError
        If the marker gave no workspace and the scene has none.
    """
    wanted = settings.from_scene
    workspace, feasible = settings.workspace, settings.feasible
    if "workspace" in wanted:
        given = getattr(scene, "workspace", None)
        if given is None:
            raise PbsInputError(
                f"{where}: the marker gives no workspace= and the scene "
                f"{getattr(scene, 'name', type(scene).__name__)!r} has no workspace; give "
                "workspace=(xmin, xmax, ymin, ymax) in the marker"
            )
        bounds = given.as_tuple() if isinstance(given, Workspace) else given
        workspace = Workspace.from_sequence(bounds, where=f"{where}: scene workspace")
    if "feasible" in wanted and callable(getattr(scene, "is_feasible", None)):
        feasible = scene.is_feasible
    return dataclasses.replace(
        settings, from_scene=frozenset(), workspace=workspace, feasible=feasible
    )


class SceneDefaults:
    """The settings a test's scene completed, per settings object and test key, in this
    process. Keyed by the settings' identity (held weakly), so two sessions in one process
    (pytester) never share an entry."""

    def __init__(self) -> None:
        self._entries: dict[tuple[int, str], tuple[weakref.ref[PbsSettings], PbsSettings]] = {}

    def put(self, raw: PbsSettings, key: str, resolved: PbsSettings) -> None:
        """Remember that test ``key``'s scene completed ``raw`` into ``resolved``."""
        slot = (id(raw), key)
        self._entries[slot] = (weakref.ref(raw, lambda _: self._entries.pop(slot, None)), resolved)

    def get(self, raw: PbsSettings, key: str) -> PbsSettings:
        """The completed settings of ``raw`` for test ``key`` (``raw`` itself when none)."""
        entry = self._entries.get((id(raw), key))
        return entry[1] if entry is not None and entry[0]() is raw else raw


#: This process's completed settings.
SCENE_DEFAULTS = SceneDefaults()


def levelled(
    scene: Callable[..., Scene], factors: Mapping[str, object], where: str
) -> Callable[[], Scene]:
    """The scene factory called with an item's factor levels as keyword arguments.

    Raises
    ------
    PbsUsageError
        If the factory takes none of the factors' names as keyword arguments (the same in
        every cell: said once for the session).
    """
    if not factors:
        return scene
    try:
        signature = inspect.signature(scene)
    except (TypeError, ValueError):
        signature = None
    if signature is not None:
        params = signature.parameters
        takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
        missing = [n for n in factors if n not in params and not takes_any]
        if missing:
            raise PbsUsageError(
                f"{where}: the scene factory {scene!r} takes no keyword argument "
                f"{', '.join(map(repr, missing))}, but the marker's factors= name "
                f"{'it' if len(missing) == 1 else 'them'}; make the factory accept each "
                "factor (run() calls it with the item's levels, e.g. "
                "scene(distractor='green_cylinder')) or loop over pbs_cell.positions and "
                "use pbs_cell.factors yourself"
            )
    return functools.partial(scene, **factors)
