"""The bundled example (``examples/test_bundled_policy.py``) against each protocol: its ACT
checkpoint behind ``pytest-pbs serve``'s openpi server, the loopback vla-eval stand-in and the
loopback OpenVLA-OFT stand-in, ``--pbs-policy=<address>`` on a 2 x 2 grid, K = 1."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("msgpack")
pytest.importorskip("websockets")
pytest.importorskip("json_numpy")
pytest.importorskip("lerobot")
pytest.importorskip("mujoco")

from loopback_servers import (
    loopback_oft_server,
    loopback_vla_eval_server,
    scene_policy_model,
    tabletop_oft_model,
    tabletop_vla_eval_model,
)

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "test_bundled_policy.py"
BUNDLED = ROOT / "examples" / "checkpoints" / "act_tabletop"
IMAGE_SIZE = 64  # examples/conftest.py's

pytestmark = [pytest.mark.slow, pytest.mark.sim]


@pytest.fixture(scope="module")
def bundled_chunks() -> Any:
    """The bundled ACT as a chunk model (its own 10-action chunk per observation)."""
    from pytest_pbs.policies.lerobot_policy import load_policy

    return scene_policy_model(load_policy(BUNDLED, num_threads=1), chunk=10)


@pytest.fixture(params=["openpi", "vla-eval", "oft"])
def served(request: pytest.FixtureRequest, bundled_chunks: Any) -> Iterator[tuple[str, Any]]:
    if request.param == "openpi":
        from pytest_pbs.policies.serve import OpenpiPolicyServer, load_served_policy

        with OpenpiPolicyServer(load_served_policy(str(BUNDLED), num_threads=1)) as server:
            yield server.uri, server
    elif request.param == "vla-eval":
        with loopback_vla_eval_server(tabletop_vla_eval_model(bundled_chunks)) as server:
            yield server.uri, server
    else:
        with loopback_oft_server(tabletop_oft_model(bundled_chunks, IMAGE_SIZE)) as server:
            yield server.uri, server


def test_bundled_example_runs_against_the_server(served: tuple[str, Any], tmp_path: Path) -> None:
    uri, _ = served
    report = tmp_path / "report"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            str(EXAMPLE),
            f"--pbs-policy={uri}",
            "--pbs-grid=2",
            "--pbs-k=1",
            "--pbs-permutations=99",
            f"--pbs-report={report}",
            "-p",
            "no:cacheprovider",
            "-p",
            "no:xdist",
            "-q",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert "4 passed" in run.stdout, run.stdout[-3000:] + run.stderr[-3000:]
    (log,) = report.glob("*.rollouts.jsonl")
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    rollouts = [r for r in lines[1:] if "failed" in r]
    assert len(rollouts) == 4
    assert all(r.get("error") is None for r in rollouts), rollouts
    assert all(r["steps"] > 0 for r in rollouts)
    (summary,) = report.glob("*.report.json")
    assert json.loads(summary.read_text())["policy"] == uri  # the report names the server
