"""The scene registry: names a user can give ``load_scene``, ``--scene``, and a manifest.

Three ways a scene gets a name, looked up in this order:

1. **Registered at run time**: :func:`register_scene` (``register_scene("my-table",
   "mypkg.scenes:MyTable")``), e.g. from a ``conftest.py``.
2. **An entry point** of a distribution in the environment, group ``pytest_pbs.scenes``::

       [project.entry-points."pytest_pbs.scenes"]
       my-table = "mypkg.scenes:MyTable"

   so every command of every process (``pytest-pbs collect``, ``finetune``, ``mitigate``,
   ``report --scene``) finds it with nothing imported first.
3. **Built in**: ``tabletop`` (native MuJoCo), ``robosuite-lift``, ``libero``.

Any spec of the form ``module:Class`` (or ``module:function``) is also accepted as it is,
without registering. Nothing is imported until a scene is built.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError

__all__ = [
    "ENTRY_POINT_GROUP",
    "SCENES",
    "SceneEntry",
    "register_scene",
    "registered_scenes",
    "resolve_scene",
    "scene_spec",
]

#: The entry-point group a distribution registers its scenes under.
ENTRY_POINT_GROUP = "pytest_pbs.scenes"


@dataclass(frozen=True)
class SceneEntry:
    """Where a scene's constructor lives and what it needs.

    Attributes
    ----------
    name : str
        The registered name.
    target : str
        ``"module:attribute"``: a class (or function) called with the scene's keyword
        arguments.
    needs : tuple of (module, extra)
        Third-party modules checked before the import, each with the pip extra that brings it
        (a missing one raises :class:`~pytest_pbs.errors.PbsMissingExtraError`).
    origin : str
        ``"built in"``, ``"entry point of <distribution>"`` or ``"registered"``.
    """

    name: str
    target: str
    needs: tuple[tuple[str, str], ...] = ()
    origin: str = "registered"


_BUILT_IN = (
    SceneEntry(
        "tabletop", "pytest_pbs.sim.tabletop:TabletopScene", (("mujoco", "sim"),), "built in"
    ),
    SceneEntry(
        "robosuite-lift",
        "pytest_pbs.sim.robosuite_lift:RobosuiteLiftScene",
        (("mujoco", "robosuite"), ("robosuite", "robosuite")),
        "built in",
    ),
    # LIBERO (robosuite 1.4.0) lives in its own venv; the backend raises the error saying so.
    SceneEntry("libero", "pytest_pbs.sim.libero:LiberoScene", (), "built in"),
)
_REGISTERED: dict[str, SceneEntry] = {}


def register_scene(name: str, target: str | Callable[..., object]) -> None:
    """Register a scene under ``name`` for this process.

    Parameters
    ----------
    name
        The name ``load_scene`` and the commands' ``--scene`` accept.
    target
        ``"module:Class"``, or the class (or factory function) itself, which must be
        importable by that path (``module`` and qualified name) so other processes find it.
    """
    if not name or ":" in name:
        raise PbsInputError(f"invalid scene name {name!r}: give a non-empty name without ':'")
    spec = target if isinstance(target, str) else _spec_of(target)
    _check_target(spec, f"register_scene({name!r}, ...)")
    _REGISTERED[name] = SceneEntry(name, spec)


def _spec_of(target: Callable[..., object]) -> str:
    module = getattr(target, "__module__", None)
    qualname = getattr(target, "__qualname__", None)
    if not module or not qualname or "<locals>" in qualname:
        raise PbsInputError(
            f"scene {target!r} has no importable path (module:name): define it at the top "
            "level of a module, or register it as 'module:Class'"
        )
    return f"{module}:{qualname}"


def _check_target(spec: str, where: str) -> None:
    module, sep, attribute = spec.partition(":")
    if not sep or not module or not attribute:
        raise PbsInputError(f"invalid scene target {spec!r} from {where}: expected 'module:Class'")


def _entry_points() -> Iterator[SceneEntry]:
    for point in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        distribution = getattr(point.dist, "name", None) or "?"
        yield SceneEntry(point.name, point.value, (), f"entry point of {distribution}")


def registered_scenes() -> dict[str, SceneEntry]:
    """Every scene name known to this process: built in, entry points, then registered
    (a later source wins for the same name)."""
    entries = {entry.name: entry for entry in _BUILT_IN}
    entries.update({entry.name: entry for entry in _entry_points()})
    entries.update(_REGISTERED)
    return entries


class _SceneNames(Mapping[str, SceneEntry]):
    """A live, read-only view of :func:`registered_scenes` (``name in SCENES`` and sorting
    keep working where the old module dict was used)."""

    def __getitem__(self, name: str) -> SceneEntry:
        return registered_scenes()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(registered_scenes())

    def __len__(self) -> int:
        return len(registered_scenes())


#: Name -> :class:`SceneEntry` of every known scene (a live view).
SCENES: Mapping[str, SceneEntry] = _SceneNames()


def resolve_scene(spec: str, where: str = "load_scene") -> Callable[..., object]:
    """The constructor of the scene named or addressed by ``spec``.

    Parameters
    ----------
    spec
        A registered name (:func:`registered_scenes`) or ``"module:Class"``.
    where
        Where the spec came from, for the error message (``"--scene"``, a manifest...).

    Raises
    ------
    PbsInputError
        If ``spec`` is neither a known name nor an importable ``module:Class``.
    PbsMissingExtraError
        If a built-in scene's simulator is not installed.
    """
    entries = registered_scenes()
    entry = entries.get(spec)
    if entry is None:
        if ":" not in spec:
            valid = ", ".join(sorted(entries))
            raise PbsInputError(
                f"unknown scene {spec!r} from {where}; known scenes: {valid} (or give "
                f"'module:Class', or register one under the {ENTRY_POINT_GROUP!r} entry-point "
                "group)"
            )
        _check_target(spec, where)
        entry = SceneEntry(spec, spec)
    for module, extra in entry.needs:
        if importlib.util.find_spec(module) is None:
            raise PbsMissingExtraError(module, extra=extra)
    module_name, _, attribute = entry.target.partition(":")
    try:
        found: object = importlib.import_module(module_name)
        for part in attribute.split("."):
            found = getattr(found, part)
    except (ImportError, AttributeError) as exc:
        if isinstance(exc, PbsMissingExtraError):
            raise
        raise PbsInputError(
            f"scene {spec!r} from {where} ({entry.origin}: {entry.target}) cannot be imported: "
            f"{type(exc).__name__}: {exc}"
        ) from None
    if not callable(found):
        raise PbsInputError(f"scene {spec!r} from {where}: {entry.target} is not callable")
    return found


def scene_spec(scene: object) -> str:
    """The name a scene object is found again by in another process: its registered name
    when that name resolves to its class, else ``"module:Class"``."""
    cls = type(scene)
    target = f"{cls.__module__}:{cls.__qualname__}"
    name = getattr(scene, "name", None)
    entry = registered_scenes().get(name) if isinstance(name, str) else None
    if entry is not None and entry.target == target:
        return entry.name
    return target
