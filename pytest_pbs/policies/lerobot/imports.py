"""Import only what loading one LeRobot policy needs: the two import-deferral mechanisms.

**Deferred packages** (:func:`defer_policies_package`): ``lerobot.policies``'s ``__init__``
imports the configuration of every policy type (and through GR00T's, its model code);
``lerobot.processor``'s imports every processor step, the tokenizer's among them (hence
transformers and scikit-learn). Each stands in ``sys.modules`` as a :class:`DeferredPackage`
whose ``__init__`` runs only when a name it defines is first asked for, so a checkpoint imports
its own type's modules alone (:mod:`.loading`).

**Modules kept off the path** (:func:`lean_imports`): loading an ACT checkpoint imports, at
module level of lerobot 0.4's own modules, a few names from modules that drag in most of the
machine's Python packages and are not used to load or run a policy:
``lerobot.configs.policies`` -> ``lerobot.optim.optimizers`` takes three JSON helpers from
``lerobot.datasets.utils`` (which imports ``datasets``, pandas, pyarrow); ``lerobot.utils.utils``
takes the progress-bar switches of ``datasets.utils.logging`` (the
whole ``datasets`` package); ``lerobot.processor.normalize_processor`` names
``LeRobotDataset`` in two annotations; ``lerobot.policies.pretrained`` names
``TrainPipelineConfig`` (``lerobot.configs.train``: environments, robots, motors, deepdiff,
PyAV); and ``torchvision.ops.roi_align`` takes ``is_compile_supported`` from
``torch._dynamo.utils`` (all of ``torch._dynamo``, sympy and triton's front end), which only
``roi_align`` itself calls.

:func:`lean_imports` is a context manager: while it is open, each such module (:data:`OFF_PATH`)
not imported yet stands in ``sys.modules`` as an :class:`OffPathModule`, and
``from module import name`` of a listed name binds a :class:`Deferred` reference. The first
real use of a reference (a call, an attribute, ``isinstance``, subclassing) imports the real
module and forwards to the real object; so does asking the stand-in for any other name. On
exit the stand-ins that were never needed leave ``sys.modules``, so every later import is the
normal one. A module whose listed names are not all defined at its top level (another
version of the package) is imported normally, and :func:`forget_modules_since` lets a caller
undo a load that failed under the stand-ins and load again without them.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import os
import re
import sys
import types
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = [
    "OFF_PATH",
    "Deferred",
    "DeferredPackage",
    "OffPathModule",
    "defer_policies_package",
    "defines_at_top_level",
    "forget_modules_since",
    "init_exports",
    "lean_imports",
    "real_module",
    "top_level_names",
]

#: module -> the names ACT's import path takes from it with ``from module import name``.
OFF_PATH: dict[str, tuple[str, ...]] = {
    "lerobot.datasets.utils": (
        "build_dataset_frame",
        "flatten_dict",
        "unflatten_dict",
        "write_json",
    ),
    "lerobot.datasets.lerobot_dataset": ("LeRobotDataset",),
    "lerobot.configs.train": ("TrainPipelineConfig",),
    "datasets.utils.logging": ("disable_progress_bar", "enable_progress_bar"),
    "torch._dynamo.utils": ("is_compile_supported",),
}


def real_module(name: str) -> types.ModuleType:
    """The real module ``name``, imported now if only its stand-in was there."""
    module = sys.modules.get(name)
    if isinstance(module, OffPathModule):
        del sys.modules[name]
        module = None
    if module is None:
        module = importlib.import_module(name)
    return module


class Deferred:
    """A name imported from an :class:`OffPathModule`: the real object on first use.

    Calls, attribute access, ``isinstance`` / ``issubclass`` checks against it and subclassing
    it all import the real module first and then act on the real object.
    """

    __slots__ = ("_pbs_module", "_pbs_name", "_pbs_target")

    def __init__(self, module: str, name: str) -> None:
        self._pbs_module = module
        self._pbs_name = name
        self._pbs_target: Any = None

    def resolve(self) -> Any:
        """The real object (importing its module the first time)."""
        if self._pbs_target is None:
            self._pbs_target = getattr(real_module(self._pbs_module), self._pbs_name)
        return self._pbs_target

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.resolve()(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_pbs_"):
            raise AttributeError(name)
        return getattr(self.resolve(), name)

    def __instancecheck__(self, instance: Any) -> bool:
        return isinstance(instance, self.resolve())

    def __subclasscheck__(self, subclass: type) -> bool:
        return issubclass(subclass, self.resolve())

    def __mro_entries__(self, bases: tuple[Any, ...]) -> tuple[Any, ...]:
        return (self.resolve(),)

    def __repr__(self) -> str:
        return f"<deferred {self._pbs_module}.{self._pbs_name}>"


class OffPathModule(types.ModuleType):
    """Stand-in for a module kept off the import path (see the module docstring).

    While its :func:`lean_imports` block is open, a listed name gives a :class:`Deferred`;
    any other name, or any name after the block, imports the real module and answers from it.
    """

    _pbs_names: frozenset[str]
    _pbs_open: bool

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name.startswith("_pbs_"):
            raise AttributeError(name)
        if self._pbs_open and name in self._pbs_names:
            return Deferred(self.__name__, name)
        return getattr(real_module(self.__name__), name)


def _module_file(name: str) -> str | None:
    """The ``.py`` file of module ``name`` (not a package), found along ``sys.path`` folder by
    folder without importing any of its parents; None where there is no such file."""
    *packages, leaf = name.split(".")
    folders = [entry or os.getcwd() for entry in sys.path if isinstance(entry, str)]
    for part in packages:
        folders = [
            os.path.join(folder, part)
            for folder in folders
            if os.path.isdir(os.path.join(folder, part))
        ]
        regular = [f for f in folders if os.path.isfile(os.path.join(f, "__init__.py"))]
        if regular:  # a regular package shadows namespace portions
            folders = regular[:1]
    for folder in folders:
        if os.path.isdir(os.path.join(folder, leaf)):
            return None  # a package, not a module
        candidate = os.path.join(folder, leaf + ".py")
        if os.path.isfile(candidate):
            return candidate
    return None


def top_level_names(path: str | Path) -> set[str]:
    """Names a module file binds at its top level (defs, classes, assignments, imports)."""
    try:
        return _names_bound_in(Path(path).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return set()


def _names_bound_in(source: str) -> set[str]:
    """:func:`top_level_names` of a module's source text (empty where it does not parse)."""
    try:
        tree = ast.parse(source)
    except (SyntaxError, ValueError):
        return set()
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names.update(t.id for t in node.targets if isinstance(t, ast.Name))
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, ast.Import | ast.ImportFrom):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return names


def defines_at_top_level(path: str | Path, names: tuple[str, ...]) -> bool:
    """Whether the module file ``path`` binds every one of ``names`` at its top level.

    A line-start ``def``/``class``/assignment of the name settles it without parsing; only
    when some name is bound otherwise (an import, say) is the source parsed, as
    :func:`top_level_names` does. Parsing lerobot's ``datasets/utils.py`` and the other modules
    of :data:`OFF_PATH` took 90 ms of every policy load; the scan takes 4 ms.
    """
    try:
        source = Path(path).read_text()
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    unseen = [
        name
        for name in names
        if not re.search(
            rf"^(?:(?:async[ \t]+)?def|class)[ \t]+{re.escape(name)}\b"
            rf"|^{re.escape(name)}[ \t]*[:=]",
            source,
            re.MULTILINE,
        )
    ]
    return not unseen or set(unseen) <= _names_bound_in(source)


def _stand_in(name: str, names: tuple[str, ...]) -> OffPathModule | None:
    """A stand-in for ``name``, or None where it is imported already, is not installed here,
    or does not define every one of ``names`` at its top level."""
    if name in sys.modules:
        return None
    try:
        origin = _module_file(name)
    except OSError:
        return None
    if origin is None or not defines_at_top_level(origin, names):
        return None
    module = OffPathModule(name)
    module.__file__ = origin
    module._pbs_names = frozenset(names)
    module._pbs_open = True
    return module


@contextmanager
def lean_imports(off_path: dict[str, tuple[str, ...]] | None = None) -> Iterator[list[str]]:
    """Keep the modules of ``off_path`` (default :data:`OFF_PATH`) off the imports inside.

    Yields
    ------
    list of str
        The modules that stood in ``sys.modules`` (empty: nothing was kept off).
    """
    standing: dict[str, OffPathModule] = {}
    for name, names in (OFF_PATH if off_path is None else off_path).items():
        module = _stand_in(name, names)
        if module is not None:
            sys.modules[name] = module
            standing[name] = module
    try:
        yield list(standing)
    finally:
        for name, module in standing.items():
            module._pbs_open = False
            if sys.modules.get(name) is module:
                del sys.modules[name]


def forget_modules_since(before: set[str], prefixes: tuple[str, ...]) -> None:
    """Drop from ``sys.modules`` the modules under ``prefixes`` not in ``before``.

    After a load under :func:`lean_imports` failed, the modules it imported may hold
    :class:`Deferred` references; dropping them makes the next import run them again with
    the real names.
    """
    for name in [n for n in sys.modules if n not in before]:
        if name.split(".")[0] in prefixes:
            del sys.modules[name]


# ---------------------------------------------------------------------- deferred packages
class DeferredPackage(types.ModuleType):
    """A package whose ``__init__`` runs only when a name it defines is first asked for.

    ``lerobot.policies``'s ``__init__`` imports the configuration of every policy type (and
    through GR00T's, its model code); ``lerobot.processor``'s imports every processor step,
    the tokenizer's among them (hence transformers and scikit-learn). Importing one
    submodule needs only the package's ``__path__``. Where the ``__init__`` is nothing but
    ``from .submodule import name`` lines (``exports``), asking for such a name imports that
    submodule alone and returns the very object the ``__init__`` would have bound; any other
    name runs the real ``__init__`` once, so ``from lerobot.policies import ACTConfig`` or
    ``lerobot.processor.TokenizerProcessorStep`` elsewhere still work.
    """

    _pbs_exports: dict[str, str]
    _pbs_loaded: bool

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or self.__dict__.get("_pbs_loaded", False):
            raise AttributeError(name)
        exports: dict[str, str] = self.__dict__.get("_pbs_exports", {})
        if name in exports or importlib.util.find_spec(f"{self.__name__}.{name}") is not None:
            submodule = importlib.import_module(f"{self.__name__}.{exports.get(name, name)}")
            value = getattr(submodule, name) if name in exports else submodule
            setattr(self, name, value)
            return value
        self.load_fully()
        return getattr(self, name)

    def load_fully(self) -> None:
        """Run the package's real ``__init__`` (once)."""
        if self.__dict__.get("_pbs_loaded", False):
            return
        self._pbs_loaded = True
        spec = self.__spec__
        if spec is not None and spec.loader is not None:
            spec.loader.exec_module(self)


def init_exports(origin: str | None) -> dict[str, str]:
    """``name -> submodule`` for an ``__init__`` made only of ``from .sub import name`` lines
    (besides its docstring and ``__all__``); empty where it does anything else."""
    if origin is None:
        return {}
    try:
        tree = ast.parse(Path(origin).read_text())
    except (OSError, SyntaxError, ValueError):
        return {}
    exports: dict[str, str] = {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            if "." in node.module or any(alias.name == "*" for alias in node.names):
                return {}
            for alias in node.names:
                exports[alias.asname or alias.name] = node.module
        elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            continue  # the docstring
        elif isinstance(node, ast.Assign) and all(
            isinstance(target, ast.Name) and target.id == "__all__" for target in node.targets
        ):
            continue
        else:
            return {}
    return exports


def _defer_package(name: str, per_name: bool) -> None:
    """Put ``name`` (a subpackage of lerobot) in ``sys.modules`` as a :class:`DeferredPackage`
    of its own spec, unless it is imported already; ``per_name``: resolve the names its
    ``__init__`` imports one submodule at a time."""
    if name in sys.modules:
        return
    import lerobot

    spec = importlib.util.find_spec(name)
    if spec is None or spec.submodule_search_locations is None:
        return
    package = DeferredPackage(spec.name)
    package.__spec__ = spec
    package.__path__ = list(spec.submodule_search_locations)
    package.__file__ = spec.origin
    package.__package__ = spec.name
    package.__loader__ = spec.loader
    package._pbs_exports = init_exports(spec.origin) if per_name else {}
    sys.modules[spec.name] = package
    setattr(lerobot, name.rsplit(".", 1)[-1], package)


def defer_policies_package() -> None:
    """Defer ``lerobot.policies`` (whole) and ``lerobot.processor`` (name by name), unless they
    are imported already."""
    _defer_package("lerobot.policies", per_name=False)
    _defer_package("lerobot.processor", per_name=True)
