"""Fixtures of the example PBS test: the bundled scene and a LeRobot policy checkpoint.

``--pbs-policy=PATH`` tests another LeRobot checkpoint (a ``save_pretrained`` folder) in the
same scene; the default is the bundled one, ``examples/checkpoints/act_tabletop``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest

#: The checkpoint trained by ``examples/train_policy.py`` and shipped with the repository.
BUNDLED_POLICY = Path(__file__).resolve().parent / "checkpoints" / "act_tabletop"
#: Camera image side the bundled policy was trained with.
IMAGE_SIZE = 64


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.getgroup("pbs").addoption(
        "--pbs-policy",
        default=None,
        metavar="PATH",
        help=f"LeRobot checkpoint folder to test (default: the bundled {BUNDLED_POLICY.name})",
    )


@pytest.fixture(scope="session")
def scene() -> Iterator[Any]:
    """The bundled tabletop scene, one per worker process."""
    from pytest_pbs.sim import load_scene

    tabletop = load_scene("tabletop", image_size=IMAGE_SIZE)
    yield tabletop
    tabletop.close()


@pytest.fixture(scope="session")
def policy(request: pytest.FixtureRequest, scene: Any) -> Any:
    """The policy under test, loaded once per worker and checked against the scene."""
    from pytest_pbs.policies.lerobot_policy import load_policy

    path = request.config.getoption("--pbs-policy") or BUNDLED_POLICY
    # One torch thread per process: pytest-xdist runs one worker per core.
    return load_policy(path, scene=scene, num_threads=1)
