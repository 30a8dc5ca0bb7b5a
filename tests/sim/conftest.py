"""Simulator-test fixtures (the ``sim`` and ``slow`` markers are registered in pyproject.toml)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest


@pytest.fixture
def tabletop() -> Iterator[object]:
    from pytest_pbs.sim import load_scene  # sets MUJOCO_GL before mujoco is imported

    pytest.importorskip("mujoco")

    scene = load_scene("tabletop")
    yield scene
    scene.close()
