"""The bundled sampling checkpoint (``examples/checkpoints/diffusion_tabletop``, a LeRobot
DiffusionPolicy trained here) on the bundled example: the same outcome and step count, rollout
by rollout, whatever ``-n``, ``--pbs-batch`` or the executor (Ray on loopback).

Its actions are drawn from noise, so this holds only because the rollout seed reaches the
policy (``reset(seed=...)`` / ``reset_slot(slot, seed)``, one generator per slot).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CHECKPOINT = REPO / "examples" / "checkpoints" / "diffusion_tabletop"

pytestmark = [pytest.mark.slow, pytest.mark.sim]


def _run(report: Path, *mode: str) -> list[tuple[object, ...]]:
    """Run the bundled example on 2 x 2, K = 2 with the checkpoint; its rollouts, sorted."""
    command = [
        sys.executable, "-m", "pytest", "examples/test_bundled_policy.py", *mode,
        f"--pbs-policy={CHECKPOINT}", "--pbs-grid=2", "--pbs-k=2", "--pbs-seed=3",
        f"--pbs-report={report}", "-p", "no:cacheprovider", "-p", "no:randomly", "-q",
    ]  # fmt: skip
    done = subprocess.run(
        command, cwd=REPO, capture_output=True, text=True, timeout=600, env=dict(os.environ)
    )
    assert done.returncode in (0, 1), done.stdout[-3000:] + done.stderr[-3000:]
    (log,) = report.glob("*.rollouts.jsonl")
    rows = [json.loads(line) for line in log.read_text().splitlines()[1:]]
    return sorted((*r["cell"], r["k"], r["seed"], r["failed"], r["steps"]) for r in rows)


def test_the_sampling_checkpoint_gives_the_same_rollouts_across_n_batch_and_ray(
    tmp_path: Path, ray_env: Path
) -> None:
    pytest.importorskip("lerobot")
    pytest.importorskip("ray")
    assert (CHECKPOINT / "model.safetensors").is_file(), f"{CHECKPOINT} is missing"
    reference = _run(tmp_path / "n0-b1", "-n", "0", "--pbs-batch=1")
    assert len(reference) == 8
    modes = {
        "n2-b1": ("-n", "2", "--pbs-batch=1"),
        "n0-b2": ("-n", "0", "--pbs-batch=2"),
        "ray-b1": ("-p", "no:xdist", "--pbs-executor=ray", "--pbs-ray-address=local",
                   "--pbs-ray-cpus=1", "--pbs-ray-actors=2", "--pbs-batch=1"),
    }  # fmt: skip
    for name, mode in modes.items():
        assert _run(tmp_path / name, *mode) == reference, f"{name} differs from -n 0 -b 1"
