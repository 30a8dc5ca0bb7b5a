"""Fixtures of the example PBS test: the policy under test, as a picklable factory.

``--pbs-policy`` names the policy (default: the bundled ``examples/checkpoints/act_tabletop``):
``PATH`` (a LeRobot ``save_pretrained`` folder), ``ws://HOST:PORT`` (an openpi server, e.g.
``pytest-pbs serve``), ``vla-eval://HOST:PORT`` (a vla-eval model server) or
``http://HOST:PORT/act`` (an OpenVLA-OFT server); see
:func:`pytest_pbs.policies.open_policy`. ``pbs_cell.run`` builds it once per worker.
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
    parser.getgroup("pbs").addoption(
        "--pbs-policy-device",
        default="cpu",
        metavar="DEVICE",
        help="torch device a checkpoint runs on in each worker, e.g. cuda (default cpu)",
    )
    parser.getgroup("pbs").addoption(
        "--pbs-domain-shift",
        default=None,
        metavar="NAME",
        help="run the scene under a domain shift (robot, robot-strong: a 'real' stand-in for "
        "checking trial sheets without a robot; default none)",
    )
    parser.getgroup("pbs").addoption(
        "--pbs-factors",
        action="store_true",
        default=False,
        help="also run examples/test_factors.py (factor axes crossed with the grid); it runs "
        "anyway when named on the command line",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Leave out the factor tests unless asked for (``make demo`` runs the main job alone)."""
    if config.getoption("--pbs-factors") or any("test_factors" in a for a in config.args):
        return
    left_out = [i for i in items if i.path.name == "test_factors.py"]
    if left_out:
        config.hook.pytest_deselected(items=left_out)
        items[:] = [i for i in items if i.path.name != "test_factors.py"]


@pytest.fixture(scope="session")
def scene_factory(request: pytest.FixtureRequest) -> Any:
    """The scene every rollout runs in, as a picklable factory (built once per worker and slot)."""
    from pytest_pbs.sim import load_scene

    shift = request.config.getoption("--pbs-domain-shift")
    if shift is None:
        return partial(load_scene, "tabletop", image_size=IMAGE_SIZE)
    return partial(load_scene, "tabletop", image_size=IMAGE_SIZE, domain_shift=shift)


@pytest.fixture(scope="session")
def policy_factory(request: pytest.FixtureRequest, scene_factory: Any) -> Any:
    """A picklable factory of the policy under test: ``pbs_cell.run`` builds it once per worker.
    It sees the scene (a checkpoint is checked against its observations; a server's observation
    mapping and action length come from it)."""
    from pytest_pbs.policies import open_policy

    spec = request.config.getoption("--pbs-policy") or BUNDLED_POLICY
    device = str(request.config.getoption("--pbs-policy-device"))
    # One torch thread per process: pytest-xdist runs one worker per core.
    return partial(open_policy, str(spec), scene=scene_factory, device=device, num_threads=1)
