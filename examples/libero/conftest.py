"""Fixtures of the LIBERO example: a LIBERO task as the scene, a policy behind openpi's protocol.

Runs from the LIBERO venv (``make setup-libero``; LIBERO pins robosuite 1.4.0, the main
``.venv`` has 1.5.1). Scene settings come from environment variables, so that the workspace
is known when the test module is imported (and every xdist worker sees the same):

``PBS_LIBERO_SUITE`` (``libero_spatial``), ``PBS_LIBERO_TASK`` (0), ``PBS_LIBERO_DISTRACTOR``
(the task's first non-target object), ``PBS_LIBERO_HORIZON`` (LIBERO's own: 220 for
spatial), ``PBS_LIBERO_IMAGE_SIZE`` (64, the bundled policy's; openpi renders 256),
``PBS_LIBERO_CAMERAS`` (``agentview``; pi0 wants ``agentview,robot0_eye_in_hand``),
``PBS_LIBERO_REPLAN`` (5).

Without ``--pbs-policy`` the policy under test is the bundled one,
``checkpoints/act_libero_spatial0`` (LeRobot ACT trained here on scripted-expert demos of
libero_spatial task 0 by ``train_libero_policy.py``; it reads ``agentview`` at 64 px and the
8-d state). ``--pbs-policy=ws://HOST:PORT`` sends the observations to that openpi server
(pi0 / pi0.5), ``vla-eval://HOST:PORT`` to a vla-eval model server, ``http://HOST:PORT/act``
to an OpenVLA-OFT server, ``PATH`` to another LeRobot checkpoint, and ``reach-down`` to a
LIBERO-shaped stand-in (``libero_example.py``, never solves the task) served on loopback by
``pytest_pbs.policies.serve`` and reached over openpi's protocol. The option is shared with
``examples/conftest.py``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from libero_example import (  # type: ignore[import-not-found]
    ReachDownPolicy,
    open_exact,
    settings,
)

#: The policy trained by ``train_libero_policy.py`` and shipped with the repository.
BUNDLED_POLICY = Path(__file__).resolve().parent / "checkpoints" / "act_libero_spatial0"
#: ``--pbs-policy`` value naming the loopback stand-in.
STAND_IN = "reach-down"


def pytest_addoption(parser: pytest.Parser) -> None:
    # examples/conftest.py (loaded first) defines --pbs-policy; define it only when run alone.
    with contextlib.suppress(ValueError):
        parser.getgroup("pbs").addoption(
            "--pbs-policy",
            default=None,
            metavar="PATH|ws://H:P|vla-eval://H:P|http://H:P/act",
            help="policy or policy server to test (default: the bundled act_libero_spatial0; "
            f"{STAND_IN!r}: a loopback openpi stand-in)",
        )


@pytest.fixture(scope="session")
def policy_factory(request: pytest.FixtureRequest) -> Iterator[Any]:
    """A picklable factory of the policy: the bundled checkpoint, ``--pbs-policy``, or for
    ``reach-down`` an openpi client to a loopback stand-in server started here
    (``pbs_cell.run`` builds the policy once per worker)."""
    from pytest_pbs.policies.remote import LiberoObservationMapping

    spec = request.config.getoption("--pbs-policy")
    replan = int(os.environ.get("PBS_LIBERO_REPLAN", "5"))
    server = None
    if spec is None and not (BUNDLED_POLICY / "config.json").is_file():
        raise pytest.UsageError(
            f"the bundled LIBERO policy is missing ({BUNDLED_POLICY}); train it with "
            "examples/libero/train_libero_policy.py all, or pass --pbs-policy"
        )
    if spec is None or (Path(spec) / "config.json").is_file():
        from pytest_pbs.sim import load_scene

        # open_policy checks the checkpoint against one observation of the example's scene;
        # one torch thread per process: pytest-xdist runs one worker per core.
        scene = partial(load_scene, "libero", **settings())
        path = str(BUNDLED_POLICY if spec is None else spec)
        yield partial(open_exact, path, scene=scene, num_threads=1)
        return
    if spec == STAND_IN:
        from pytest_pbs.policies.serve import OpenpiPolicyServer

        server = OpenpiPolicyServer(ReachDownPolicy(), metadata={"policy": "reach-down toy"})
        server.start()
        spec = server.uri
    options: dict[str, Any] = {}
    if str(spec).startswith(("ws://", "wss://")):
        options["replan_steps"] = replan  # openpi's LIBERO client replans every 5 steps
        # what open_policy(scene=...) picks for LIBERO's agentview camera and 8-d state
        options["mapping"] = LiberoObservationMapping(state_dim=8)
        options["action_dim"] = 7
    yield partial(open_exact, str(spec), **options)
    if server is not None:
        server.stop()
