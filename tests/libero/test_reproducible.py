"""A LIBERO map is reproducible: the same rollouts, outcomes and step counts however it is run.

The example (the bundled policy, LIBERO's own success check) runs on a 2 x 2 grid, K = 2, four
ways at once: twice in one process each, over two xdist workers, and with two rollouts stepped
in lockstep (``--pbs-batch=2``). Every rollout's position, seed, outcome and step count must be
the same in all four rollout logs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

from pytest_pbs.errors import PbsMissingExtraError  # noqa: E402
from pytest_pbs.sim.libero import ensure_libero_config  # noqa: E402

try:
    ensure_libero_config()
except PbsMissingExtraError as exc:
    pytest.skip(
        f"LIBERO lives in its own venv: run `make setup-libero` and "
        f"`.venv-libero/bin/python -m pytest tests/libero` ({exc})",
        allow_module_level=True,
    )

REPO = Path(__file__).resolve().parents[2]
#: The run modes compared: plain twice, two xdist workers, two rollouts in lockstep.
MODES = {
    "plain": ["-p", "no:xdist"],
    "plain-again": ["-p", "no:xdist"],
    "two-workers": ["-n", "2"],
    "batched": ["-p", "no:xdist", "--pbs-batch=2"],
}


def _start(mode: str, report: Path) -> subprocess.Popen[bytes]:
    """Start one mode's run; its output goes to ``report``/output.txt."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    report.mkdir(parents=True)
    with (report / "output.txt").open("wb") as output:
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pytest",
                "examples/libero",
                *MODES[mode],
                "-p",
                "no:cacheprovider",
                "-p",
                "no:randomly",
                "--pbs-grid=2",
                "--pbs-k=2",
                "--pbs-permutations=0",
                f"--pbs-report={report}",
                "-q",
            ],
            env=env,
            cwd=REPO,
            stdout=output,
            stderr=subprocess.STDOUT,
        )


def _rollouts(mode: str, run: subprocess.Popen[bytes], report: Path) -> list[tuple[object, ...]]:
    """Wait for one mode's run and read its rollout log, sorted by cell and index."""
    code = run.wait(timeout=1800)
    output = (report / "output.txt").read_text(errors="replace")
    assert code in (0, 1), f"{mode} exited {code}: {output[-6000:]}"
    (log,) = report.glob("*.rollouts.jsonl")
    rows = [json.loads(line) for line in log.read_text().splitlines()[1:]]
    keys = ("k", "seed", "x", "y", "failed", "steps")
    return sorted((tuple(r["cell"]), *(r[key] for key in keys), r.get("error")) for r in rows)


def test_the_same_rollouts_in_every_mode(tmp_path: Path) -> None:
    # The four runs go at once: the same rollouts must come out under each other's load too,
    # and the test takes the time of its slowest run, not of all four in turn.
    started = {mode: _start(mode, tmp_path / mode) for mode in MODES}
    try:
        runs = {mode: _rollouts(mode, run, tmp_path / mode) for mode, run in started.items()}
    finally:
        for run in started.values():
            run.kill()  # a no-op for the runs that ended; stops the rest after a failure
    reference = runs["plain"]
    assert len(reference) == 8 and all(row[-1] is None for row in reference)
    for mode, rows in runs.items():
        assert rows == reference, f"{mode} differs from a plain run"
