"""Fault injection for tests that hand their rollouts to ``pbs_cell.run``: the scenarios of
``benchmarks/faults.py`` and ``tests/faults`` that the ``record()``-loop project of
``fault_helpers`` cannot reach.

The project has two pbs tests (2 x 2 cells, K = 6: 24 rollouts each) whose scene and policy
are ``synthetic_*`` test doubles built from picklable factories (numpy only): the failure
probability grows with the policy's bias (``PBS_POLICY_BIAS``, also in the policy's label),
so a report that mixed two policies' rollouts shows it. Faults:

- ``crash-mid-cell``: the policy calls ``os.abort()`` in rollout 4 of 6 of one cell, under
  ``-n 2``;
- ``latest-run-resume``: a finished run with policy A, then a fresh run with policy B killed
  half-way, then ``--pbs-resume``;
- ``ray-resume``: a ``--pbs-executor=ray`` run cut back to half its journaled rollouts, then
  resumed on Ray; every scene reset is logged (``PBS_RESET_LOG``) to count what ran again.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import fault_helpers as fh

from pytest_pbs.core.seeding import cell_positions
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.run.journal import read_journal_file

GRID = 2
K = 6
TESTS = ("test_first", "test_second")
TOTAL = GRID * GRID * K * len(TESTS)
CRASH_CELL = (1, 0)
CRASH_K = 3  # rollout 4 of 6

SYNTHETIC_RUN = '''
import os
import time

import numpy as np

BIAS = float(os.environ.get("PBS_POLICY_BIAS", "0"))
ABORT_SEED = int(os.environ.get("PBS_ABORT_SEED", "-1"))
DELAY = float(os.environ.get("PBS_ROLLOUT_DELAY", "0"))
RESET_LOG = os.environ.get("PBS_RESET_LOG")


class synthetic_Scene:
    """Test double: three steps; fails with probability 0.2 (0.7 in the left column) plus
    the bias the policy's action carries, drawn from the rollout's seed."""

    name = "synthetic_run_field"
    instruction = "synthetic task"
    horizon = 5
    camera_names = ()
    action_dim = 1
    control_hz = 10.0

    def reset(self, xy, seed):
        if RESET_LOG and xy is not None:  # rollouts only (a top view resets without one)
            with open(RESET_LOG, "a") as log:
                log.write(f"{seed}\\n")
        self.xy, self.t, self.bias = xy, 0, 0.0
        self.rng = np.random.default_rng(seed)
        return {"observation.state": np.zeros(1), "synthetic.seed": seed}

    def step(self, action):
        if DELAY:
            time.sleep(DELAY)
        self.bias, self.t = float(np.asarray(action).reshape(-1)[0]), self.t + 1
        return {"observation.state": np.zeros(1)}, self.t >= 3

    def success(self):
        p = (0.7 if self.xy is not None and self.xy[0] < 0.5 else 0.2) + self.bias
        return bool(self.rng.random() >= p)

    def is_feasible(self, x, y):
        return True

    def top_view(self, size=512):
        return np.full((size, size, 3), 60, dtype=np.uint8)

    def top_view_extent(self):
        return (0.0, 1.0, 0.0, 1.0)


class synthetic_Policy:
    """Test double: acts its bias; aborts the process on the first step of the rollout
    seeded ABORT_SEED (the scene's first observation tells it the seed)."""

    path = f"synthetic-policy-bias-{BIAS:g}"

    def reset(self):
        pass

    def select_action(self, observation):
        if observation.get("synthetic.seed") == ABORT_SEED:
            os.abort()
        return np.array([BIAS])
'''

RUN_TEST = """
import pytest

from synthetic_run import synthetic_Policy, synthetic_Scene



@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid={grid}, k={k})
def test_first(pbs_cell):
    pbs_cell.run(scene=synthetic_Scene, policy=synthetic_Policy)


@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid={grid}, k={k}, seed=1)
def test_second(pbs_cell):
    pbs_cell.run(scene=synthetic_Scene, policy=synthetic_Policy)
"""


def write_run_project(directory: Path) -> Path:
    """Write the two-test ``pbs_cell.run`` project into ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "synthetic_run.py").write_text(SYNTHETIC_RUN)
    path = directory / "test_synthetic_pbs.py"  # fault_helpers.command runs this file
    path.write_text(RUN_TEST.format(grid=GRID, k=K))
    return path


def crash_seed(seed: int = 0) -> int:
    """The seed of rollout ``CRASH_K`` of ``CRASH_CELL`` in a run seeded ``seed``."""
    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), GRID)
    return cell_positions(grid, *CRASH_CELL, K, seed)[CRASH_K].seed


def logs(report: Path) -> dict[str, list[dict[str, Any]]]:
    """Each test's rollout log body, by test name."""
    found = {}
    for path in sorted(report.glob("*.rollouts.jsonl")):
        name = path.name.split("__", 1)[1].removesuffix(".rollouts.jsonl")
        found[name] = [json.loads(line) for line in path.read_text().splitlines()[1:]]
    return found


def policies(report: Path) -> set[str | None]:
    """The policy labels of the reports under ``report``."""
    return {json.loads(p.read_text()).get("policy") for p in report.glob("*.report.json")}


def lost(report: Path) -> int:
    """Rollouts of either test in neither the results nor the errors of its rollout log."""
    seen = {
        (name, r["cell"][0], r["cell"][1], r["k"])
        for name, log in logs(report).items()
        for r in log
        if "k" in r
    }
    return TOTAL - len(seen)


def journaled(report: Path) -> list[tuple[str | None, str | None, tuple[int, int, int], bool]]:
    """``(run id, test, (row, col, k), errored)`` of every rollout line under ``report``."""
    found = []
    for path in sorted(report.glob("*.journal/*.jsonl")):
        journal = read_journal_file(path)
        for entry in journal.entries:
            r = entry.record
            if r.cell is not None and r.k is not None:
                found.append((journal.run, journal.test, (*r.cell, r.k), r.is_error))
    return found


def redone(report: Path, before: list[tuple[str | None, str | None, tuple, bool]]) -> int:  # type: ignore[type-arg]
    """Finished rollouts journaled in ``before`` that were journaled again afterwards."""
    finished = {(test, slot) for _, test, slot, errored in before if not errored}
    old = {run for run, _, _, _ in before}
    again = [(t, s) for run, t, s, _ in journaled(report) if run not in old]
    return sum(item in finished for item in again)


def reference(work: Path, bias: str = "0") -> Path:
    """An uninterrupted run of the project with policy bias ``bias``."""
    directory = work / "project-run"
    write_run_project(directory)
    report = work / f"run-reference-{bias}"
    if not logs(report):
        env = fh.environment(PBS_POLICY_BIAS=bias)
        result = fh.run(directory, report, "-p", "no:xdist", env=env)
        if not logs(report):
            raise AssertionError(f"the reference run wrote no rollout log:\n{result.output}")
    return report


def crash_mid_cell(work: Path) -> fh.FaultOutcome:
    """``os.abort()`` at rollout 4 of 6 of one cell under ``-n 2``: survived when that cell
    keeps its 3 finished rollouts (journaled as each ended) and errors the other 3 naming the
    crash, and every other cell equals the uninterrupted run."""
    expected = logs(reference(work))
    report = work / "run-crash"
    env = fh.environment(PBS_ABORT_SEED=str(crash_seed()))
    result = fh.run(work / "project-run", report, "-n", "2", env=env)
    got = logs(report)
    mine = [r for r in got.get("test_first", []) if tuple(r["cell"]) == CRASH_CELL]
    kept = [r for r in mine if r.get("error") is None]
    crashed = [r for r in mine if "SIGABRT" in str(r.get("error", ""))]
    reference_mine = [r for r in expected["test_first"] if tuple(r["cell"]) == CRASH_CELL]
    others = fh.without_cells(got.get("test_first", []), {CRASH_CELL})
    survived = (
        kept == reference_mine[:CRASH_K]
        and len(crashed) == K - CRASH_K
        and others == fh.without_cells(expected["test_first"], {CRASH_CELL})
        and got.get("test_second") == expected["test_second"]
    )
    return fh.FaultOutcome(
        "crash at rollout 4 of 6, pbs_cell.run (-n 2)",
        1,
        survived,
        lost(report),
        0,
        f"{len(kept)} finished kept, {len(crashed)} crash errors; exit {result.returncode}",
    )


def _run_and_kill(directory: Path, report: Path, target: int, env: dict[str, str]) -> None:
    """Start the run and SIGKILL its process group once it journaled ``target`` rollouts."""
    old = {run for run, _, _, _ in journaled(report)}
    process = subprocess.Popen(
        fh.command(directory, report, "-p", "no:xdist"),
        cwd=directory,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and process.poll() is None:
            if sum(run not in old for run, _, _, _ in journaled(report)) >= target:
                break
            time.sleep(0.005)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def latest_run_resume(work: Path) -> fh.FaultOutcome:
    """Run 1 (policy A) finishes; run 2 (fresh, policy B) is killed inside its first test;
    ``--pbs-resume`` with policy B: survived when both reports are policy B's rollout by
    rollout (nothing of run 1 mixed in) and no rollout of run 2 ran again."""
    expected = logs(reference(work, "0.2"))
    directory = work / "project-run"
    report = work / "run-latest"
    fh.run(directory, report, "-p", "no:xdist", env=fh.environment(PBS_POLICY_BIAS="0"))
    first_run = {run for run, _, _, _ in journaled(report)}
    env_b = fh.environment(PBS_POLICY_BIAS="0.2", PBS_ROLLOUT_DELAY="0.01")
    _run_and_kill(directory, report, TOTAL // 4, env_b)  # half-way through its first test
    before = [entry for entry in journaled(report) if entry[0] not in first_run]  # run 2's
    fh.run(directory, report, "-p", "no:xdist", "--pbs-resume", env=env_b)
    labels = policies(report)
    survived = logs(report) == expected and labels == {"synthetic-policy-bias-0.2"}
    return fh.FaultOutcome(
        "resume after a fresh run with another policy",
        3,
        survived,
        lost(report),
        redone(report, before),
        f"reports labelled {sorted(map(str, labels))}",
    )


def ray_environment(work: Path, **extra: str) -> dict[str, str]:
    """The subprocess environment of a loopback Ray run (session files under ``work``)."""
    import secrets

    from pytest_pbs.run.executors.ray_executor import LOOPBACK_ENV

    folder = Path(os.environ.get("RAY_TMPDIR") or work / "r")
    folder.mkdir(parents=True, exist_ok=True)
    env = fh.environment(**extra)
    env.setdefault("RAY_TMPDIR", str(folder))
    env[LOOPBACK_ENV] = "0"
    env.pop("RAY_ADDRESS", None)
    env.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(32))
    return env


def ray_resume(work: Path) -> fh.FaultOutcome:
    """A Ray run cut back to half its journaled rollouts (whole cells, as Ray journals them),
    then resumed on Ray: survived when the logs equal the uninterrupted run's and the scenes
    were reset exactly once per rollout the journal lacked."""
    expected = logs(reference(work))
    directory = work / "project-run"
    report = work / "run-ray"
    ray = ("--pbs-executor=ray", "--pbs-ray-address=local", "--pbs-ray-actors=2")
    resets = work / "ray-resets.log"
    env = ray_environment(work, PBS_RESET_LOG=str(resets))
    fh.run(directory, report, "-p", "no:xdist", *ray, env=env, timeout=300)
    for path in report.glob("*.journal/*.jsonl"):  # keep each test's first half of rollouts
        lines = path.read_bytes().splitlines(keepends=True)
        rollouts = [i for i, line in enumerate(lines) if b'"rollout"' in line]
        if rollouts:
            path.write_bytes(b"".join(lines[: rollouts[len(rollouts) // 2]]))
    before = journaled(report)
    resets.unlink(missing_ok=True)
    result = fh.run(directory, report, "-p", "no:xdist", "--pbs-resume", *ray, env=env, timeout=300)
    ran = len(resets.read_text().splitlines()) if resets.exists() else 0
    missing = TOTAL - len(before)
    survived = logs(report) == expected and ran == missing and result.returncode in (0, 1)
    return fh.FaultOutcome(
        "Ray run resumed with --pbs-resume",
        2,
        survived,
        lost(report),
        redone(report, before) + max(ran - missing, 0),
        f"{len(before)} journaled, {ran} rollouts run on resume for {missing} missing",
    )


SCENARIOS = {
    "crash-mid-cell": crash_mid_cell,
    "latest-run-resume": latest_run_resume,
    "ray-resume": ray_resume,
}
