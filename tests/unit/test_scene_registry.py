"""The scene registry: built-in names, ``module:Class``, run-time registration, entry points."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.sim import registry
from pytest_pbs.sim.registry import (
    SCENES,
    register_scene,
    registered_scenes,
    resolve_scene,
    scene_spec,
)


class SyntheticScene:
    """A scene class importable by its path (the registry never builds a simulator here)."""

    name = "synthetic-registry"

    def __init__(self, size: int = 1) -> None:
        self.size = size


@pytest.fixture(autouse=True)
def _forget_registrations(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(registry, "_REGISTERED", {})


def test_built_in_names_are_listed_and_resolve_lazily() -> None:
    assert {"tabletop", "robosuite-lift", "libero"} <= set(SCENES)
    assert SCENES["tabletop"].origin == "built in"


def test_module_class_spec_resolves_without_registering() -> None:
    constructor = resolve_scene(f"{__name__}:SyntheticScene")
    assert constructor is SyntheticScene


def test_registered_name_wins_and_scene_spec_names_it() -> None:
    register_scene("synthetic-registry", SyntheticScene)
    assert registered_scenes()["synthetic-registry"].target == f"{__name__}:SyntheticScene"
    scene = resolve_scene("synthetic-registry")(size=3)
    assert scene_spec(scene) == "synthetic-registry"


def test_unregistered_scene_spec_is_its_import_path() -> None:
    assert scene_spec(SyntheticScene()) == f"{__name__}:SyntheticScene"


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("no-such-scene", "unknown scene 'no-such-scene' from here; known scenes: "),
        ("no_such_module_xyz:Scene", "cannot be imported: ModuleNotFoundError"),
        (f"{__name__}:Missing", "cannot be imported: AttributeError"),
        (f"{__name__}:SCENES_NOT_CALLABLE", "is not callable"),
        ("module:", "expected 'module:Class'"),
    ],
)
def test_bad_specs_say_what_and_where(spec: str, message: str) -> None:
    with pytest.raises(PbsInputError, match=None) as info:
        resolve_scene(spec, "here")
    assert message in str(info.value)


SCENES_NOT_CALLABLE = 3


def test_local_class_cannot_be_registered() -> None:
    class Local:
        pass

    with pytest.raises(PbsInputError, match="no importable path"):
        register_scene("local", Local)
    with pytest.raises(PbsInputError, match="invalid scene name"):
        register_scene("a:b", "m:C")


def test_missing_simulator_names_its_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    real = registry.importlib.util.find_spec
    monkeypatch.setattr(
        registry.importlib.util,
        "find_spec",
        lambda name, *a: None if name == "robosuite" else real(name, *a),
    )
    with pytest.raises(PbsMissingExtraError, match=r"pytest-pbs\[robosuite\]"):
        resolve_scene("robosuite-lift")


def test_an_installed_distributions_entry_point_is_found(tmp_path: Path) -> None:
    """A real distribution (a dist-info folder on sys.path) registers a scene by entry point;
    a fresh process resolves and builds it by name."""
    package = tmp_path / "user_scenes_pkg"
    package.mkdir()
    (package / "__init__.py").write_text(
        textwrap.dedent(
            """
            class UserTable:
                name = "user-table"

                def __init__(self, width=2):
                    self.width = width
            """
        )
    )
    info = tmp_path / "user_scenes_pkg-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: user-scenes-pkg\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[pytest_pbs.scenes]\nuser-table = user_scenes_pkg:UserTable\n"
    )
    code = (
        "from pytest_pbs.sim import SCENES, load_scene, scene_spec\n"
        "entry = SCENES['user-table']\n"
        "scene = load_scene('user-table', width=5)\n"
        "print(entry.origin, scene.width, scene_spec(scene))\n"
    )
    env = {"PYTHONPATH": f"{tmp_path}:{Path(__file__).parents[2]}", "PATH": "/usr/bin:/bin"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["entry", "point", "of", "user-scenes-pkg", "5", "user-table"]
