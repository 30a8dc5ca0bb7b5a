"""The scene's MJCF is package data, and the expert does not import its scene's module."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import pytest_pbs
from pytest_pbs.errors import PbsInputError

pytestmark = pytest.mark.sim


def test_bundled_mjcf_lies_inside_the_package() -> None:
    from pytest_pbs.sim.tabletop import default_scene_path

    path = Path(str(default_scene_path()))
    assert path.is_file()
    assert path.is_relative_to(Path(pytest_pbs.__file__).parent / "scenes")


def test_scenes_dir_override(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pytest_pbs.sim.tabletop import TabletopScene, default_scene_path

    monkeypatch.setenv("PBS_SCENES_DIR", str(tmp_path))
    with pytest.raises(PbsInputError, match=r"not found \(from \$PBS_SCENES_DIR\)"):
        TabletopScene(cameras=())
    monkeypatch.delenv("PBS_SCENES_DIR")
    shutil.copy(str(default_scene_path()), tmp_path / "tabletop.xml")
    monkeypatch.setenv("PBS_SCENES_DIR", str(tmp_path))
    scene = TabletopScene(cameras=())
    try:
        assert scene.is_feasible(0.15, 0.0)
    finally:
        scene.close()


def test_missing_xml_path_names_the_argument(tmp_path: Path) -> None:
    from pytest_pbs.sim.tabletop import TabletopScene

    with pytest.raises(PbsInputError, match=r"not found \(from xml_path=\)"):
        TabletopScene(cameras=(), xml_path=tmp_path / "none.xml")


def test_expert_module_does_not_import_the_scene_module() -> None:
    """No cycle: sim.tabletop imports sim.expert, never the other way (not even lazily)."""
    code = (
        "import sys, pytest_pbs.sim.expert as e; "
        "assert 'pytest_pbs.sim.tabletop' not in sys.modules, sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
