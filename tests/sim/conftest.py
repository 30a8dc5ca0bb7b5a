"""Simulator-test fixtures; registers the ``sim`` and ``slow`` markers (pyproject may not)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "sim: needs a simulator (pip extra 'sim')")
    config.addinivalue_line("markers", "slow: takes more than a few seconds")


@pytest.fixture
def tabletop() -> Iterator[object]:
    from pytest_pbs.sim import load_scene  # sets MUJOCO_GL before mujoco is imported

    pytest.importorskip("mujoco")

    scene = load_scene("tabletop")
    yield scene
    scene.close()
