"""Fixtures of the example PBS test: the LeRobot policy checkpoint under test, as a factory.

``--pbs-policy=PATH`` tests another LeRobot checkpoint (a ``save_pretrained`` folder) in the
same scene; the default is the bundled one, ``examples/checkpoints/act_tabletop``.
"""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest

#: The checkpoint trained by ``examples/train_policy.py`` and shipped with the repository.
BUNDLED_POLICY = Path(__file__).resolve().parent / "checkpoints" / "act_tabletop"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.getgroup("pbs").addoption(
        "--pbs-policy",
        default=None,
        metavar="PATH",
        help=f"LeRobot checkpoint folder to test (default: the bundled {BUNDLED_POLICY.name})",
    )


@pytest.fixture(scope="session")
def policy_factory(request: pytest.FixtureRequest) -> Any:
    """A picklable factory of the policy under test: ``pbs_cell.run`` builds it once per worker
    (and checks it against the scene's observations)."""
    from pytest_pbs.policies.lerobot_policy import load_policy

    path = request.config.getoption("--pbs-policy") or BUNDLED_POLICY
    # One torch thread per process: pytest-xdist runs one worker per core.
    return partial(load_policy, str(path), num_threads=1)
