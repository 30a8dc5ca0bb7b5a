"""The bundled example (``examples/test_bundled_policy.py``) against each protocol: its ACT
checkpoint behind ``pytest-pbs serve`` (openpi), the loopback vla-eval stand-in and the loopback
OpenVLA-OFT stand-in, ``--pbs-policy=<address>`` on a 2 x 2 grid, K = 1.

The servers run in processes of their own: the checkpoint needs torch, and importing
torchvision into a process that has already rendered with MuJoCo's EGL backend crashes it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("msgpack")
pytest.importorskip("websockets")
pytest.importorskip("json_numpy")
pytest.importorskip("lerobot")
pytest.importorskip("mujoco")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
EXAMPLE = ROOT / "examples" / "test_bundled_policy.py"
BUNDLED = ROOT / "examples" / "checkpoints" / "act_tabletop"

pytestmark = [pytest.mark.slow, pytest.mark.sim]


def _environment() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}


@pytest.fixture(params=["openpi", "vla-eval", "oft"])
def server_uri(request: pytest.FixtureRequest) -> Iterator[str]:
    """The bundled ACT served over ``request.param``'s protocol, in a subprocess."""
    if request.param == "openpi":
        command = [
            sys.executable,
            "-m",
            "pytest_pbs.cli",
            "serve",
            str(BUNDLED),
            "--port",
            "0",
            "--num-threads",
            "1",
        ]
    else:
        command = [sys.executable, str(HERE / "loopback_servers.py"), request.param, str(BUNDLED)]
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=_environment()
    )
    try:
        assert proc.stdout is not None
        uri = None
        for line in proc.stdout:  # lerobot may print before the server's own line
            if line.startswith("serving ") and " at " in line:
                uri = line.split(" at ")[1].split()[0]
                break
        assert uri is not None, f"{request.param} server exited with {proc.wait()}"
        yield uri
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def _run_example(tmp_path: Path, name: str, *args: str) -> tuple[Path, list[dict]]:
    """Run the bundled example on a 2 x 2 grid; its report folder and rollout records."""
    report = tmp_path / name
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            str(EXAMPLE),
            *args,
            "--pbs-grid=2",
            "--pbs-permutations=99",
            f"--pbs-report={report}",
            "-p",
            "no:cacheprovider",
            "-p",
            "no:xdist",
            "-q",
        ],
        cwd=tmp_path,
        env=_environment(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert "4 passed" in run.stdout, run.stdout[-3000:] + run.stderr[-3000:]
    (log,) = report.glob("*.rollouts.jsonl")
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    return report, [r for r in lines[1:] if "failed" in r]


def test_bundled_example_runs_against_the_server(server_uri: str, tmp_path: Path) -> None:
    report, rollouts = _run_example(tmp_path, "report", f"--pbs-policy={server_uri}", "--pbs-k=1")
    assert len(rollouts) == 4
    errors = [r["error"] for r in rollouts if r.get("error") is not None]
    assert not errors, errors
    assert all(r["steps"] > 0 for r in rollouts)
    (summary,) = report.glob("*.report.json")
    assert json.loads(summary.read_text())["policy"] == server_uri  # the report names the server


@pytest.mark.parametrize("server_uri", ["openpi"], indirect=True)
def test_a_served_checkpoint_acts_as_it_does_in_process(server_uri: str, tmp_path: Path) -> None:
    # pytest-pbs serve advertises the checkpoint's action horizon; a client left to its default
    # replanning executes that many actions per chunk, so rollout by rollout the served
    # checkpoint's outcomes and step counts are the in-process ones (openpi's default of 5 would
    # replan twice as often and draw another map).
    _, served = _run_example(tmp_path, "served", f"--pbs-policy={server_uri}", "--pbs-k=2")
    _, local = _run_example(tmp_path, "local", "--pbs-k=2")
    key = "cell", "k"
    outcome = "x", "y", "failed", "steps", "error"
    assert len(served) == len(local) == 8
    by_rollout = {tuple(map(str, (r[f] for f in key))): r for r in local}
    pairs = [(r, by_rollout[tuple(map(str, (r[f] for f in key)))]) for r in served]
    for record, reference in pairs:
        assert [record.get(f) for f in outcome] == [reference.get(f) for f in outcome]
