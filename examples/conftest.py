"""Fixtures of the example PBS test: the bundled scene and the policy under test.

``--pbs-policy`` names the policy (default: the bundled ``examples/checkpoints/act_tabletop``):
``PATH`` (a LeRobot ``save_pretrained`` folder), ``ws://HOST:PORT`` (an openpi server, e.g.
``pytest-pbs serve``), ``vla-eval://HOST:PORT`` (a vla-eval model server) or
``http://HOST:PORT/act`` (an OpenVLA-OFT server); see
:func:`pytest_pbs.policies.open_policy`.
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
        metavar="PATH|ws://H:P|vla-eval://H:P|http://H:P/act",
        help="policy to test: a LeRobot checkpoint folder or a policy server's address "
        f"(default: the bundled {BUNDLED_POLICY.name})",
    )


@pytest.fixture(scope="session")
def scene() -> Iterator[Any]:
    """The bundled tabletop scene, one per worker process."""
    from pytest_pbs.sim import load_scene

    tabletop = load_scene("tabletop", image_size=IMAGE_SIZE)
    yield tabletop
    tabletop.close()


@pytest.fixture(scope="session")
def policy(request: pytest.FixtureRequest, scene: Any) -> Iterator[Any]:
    """The policy under test, opened once per worker (a checkpoint is checked against the
    scene; a server is connected to on the first rollout)."""
    from pytest_pbs.policies import open_policy

    spec = request.config.getoption("--pbs-policy") or BUNDLED_POLICY
    # One torch thread per process: pytest-xdist runs one worker per core.
    opened = open_policy(spec, scene=scene, num_threads=1)
    yield opened
    close = getattr(opened, "close", None)
    if callable(close):
        close()
