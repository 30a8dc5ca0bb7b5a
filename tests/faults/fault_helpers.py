"""Fault injection for pytest-pbs runs: the scenarios behind ``tests/faults`` and
``benchmarks/faults.py``.

Every scenario writes a synthetic pbs test (numpy only: ``synthetic_Scene`` / ``synthetic_Policy``
are test doubles, a Bernoulli failure field drawn from each rollout's seed) into a folder, runs
pytest on it in subprocesses, injects one fault, and compares what survives with an
uninterrupted run of the same command. A :class:`FaultOutcome` counts:

- ``lost``: rollouts (cell, k) of the test that appear in neither the final rollout log's
  results nor its errors (must be 0);
- ``redone``: rollouts finished and journaled before the fault that ran again afterwards.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pytest_pbs.run.journal import read_journal_file

REPO = Path(__file__).resolve().parents[2]
GRID = 4
K = 5
TOTAL = GRID * GRID * K
FAULT_CELL = (1, 2)

SYNTHETIC_TEST = '''
import os
import time

import numpy as np
import pytest

from pytest_pbs.run.rollout import run_rollout

FAULT = os.environ.get("PBS_FAULT", "")
FAULT_CELL = tuple(int(v) for v in os.environ.get("PBS_FAULT_CELL", "1,2").split(","))
DELAY = float(os.environ.get("PBS_ROLLOUT_DELAY", "0"))


def synthetic_failure_probability(xy):
    x, y = xy
    return 0.7 if (0.25 <= x <= 0.75 and 0.5 <= y <= 1.0) else 0.15


class synthetic_Scene:
    """Test double: three steps, success drawn from the rollout seed and the position."""

    horizon = 5
    name = "synthetic_field"
    instruction = "synthetic task"

    def reset(self, xy, seed):
        self.xy, self.t = xy, 0
        self.rng = np.random.default_rng(seed)
        return {{"observation.state": np.zeros(2)}}

    def step(self, action):
        self.t += 1
        return {{"observation.state": np.zeros(2)}}, self.t >= 3

    def success(self):
        return bool(self.rng.random() >= synthetic_failure_probability(self.xy))


class synthetic_Policy:
    """Test double: zero actions; hangs forever when told to."""

    def __init__(self, hang=False):
        self.hang = hang

    def reset(self):
        pass

    def select_action(self, observation):
        while self.hang:
            time.sleep(1.0)
        return np.zeros(2)


{policy_fixture}


@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid={grid}, k={k})
def test_policy(pbs_cell, policy):
    pbs_cell.label(scene=os.environ.get("PBS_SCENE", synthetic_Scene.name))
    here = (pbs_cell.row, pbs_cell.col) == FAULT_CELL
    if here and FAULT == "server-drop":
        policy.server_down()
    elif FAULT == "server-drop":
        policy.server_up()
    for position in pbs_cell.positions:
        if here and FAULT == "abort" and position.k == 2:
            os.abort()
        agent = synthetic_Policy(hang=here and FAULT == "hang" and position.k == 1)
        result = run_rollout(synthetic_Scene(), policy.wrap(agent), position)
        if DELAY:
            time.sleep(DELAY)
        if result.error is not None:
            pbs_cell.record(position, failed=False, error=result.error, steps=result.steps)
        else:
            pbs_cell.record(position, failed=result.failed, steps=result.steps)
'''

LOCAL_POLICY = """
class _Direct:
    def wrap(self, agent):
        return agent


@pytest.fixture(scope="session")
def policy():
    return _Direct()
"""

# The policy behind a loopback openpi server (pytest_pbs.policies.serve) that the test can take
# down and bring back on the same port; the rollouts talk to it through RemotePolicy.
REMOTE_POLICY = """
from pytest_pbs.policies.remote import RemotePolicy, to_openpi_observation
from pytest_pbs.policies.serve import OpenpiPolicyServer


class loopback_Server:
    def __init__(self):
        self.port = 0
        self.server = None
        self.server_up()
        self.client = RemotePolicy(
            f"ws://127.0.0.1:{self.port}", mapping=to_openpi_observation, replan_steps=1,
            action_dim=None, connect_timeout=0.3, timeout=5.0,
        )

    def server_up(self):
        if self.server is None:
            self.server = OpenpiPolicyServer(synthetic_Policy(), port=self.port).__enter__()
            self.port = self.server.port

    def server_down(self):
        if self.server is not None:
            self.server.__exit__(None, None, None)
            self.server = None

    def wrap(self, agent):
        return agent if agent.hang else self.client


@pytest.fixture(scope="session")
def policy():
    served = loopback_Server()
    yield served
    served.client.close()
    served.server_down()
"""


def write_project(directory: Path, *, remote: bool = False) -> Path:
    """Write the synthetic pbs test into ``directory``; returns the test file."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "test_synthetic_pbs.py"
    path.write_text(
        SYNTHETIC_TEST.format(
            grid=GRID, k=K, policy_fixture=REMOTE_POLICY if remote else LOCAL_POLICY
        )
    )
    return path


def environment(**extra: str) -> dict[str, str]:
    """The subprocess environment: this checkout first on the path, no bytecode writes."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PBS_", "PYTEST_XDIST"))}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env["MPLBACKEND"] = "Agg"
    env.pop("PYTEST_ADDOPTS", None)
    env.update(extra)
    return env


def command(directory: Path, report: Path, *args: str) -> list[str]:
    """``python -m pytest`` on the synthetic test with ``--pbs-report``."""
    return [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-p",
        "no:cacheprovider",
        "-p",
        "no:randomly",
        f"--rootdir={directory}",
        str(directory / "test_synthetic_pbs.py"),
        f"--pbs-report={report}",
        *args,
    ]


@dataclass(frozen=True)
class Run:
    """One pytest subprocess: exit code and output."""

    returncode: int
    output: str


def run(
    directory: Path,
    report: Path,
    *args: str,
    env: dict[str, str] | None = None,
    preexec: Callable[[], None] | None = None,
    timeout: float = 120,
) -> Run:
    """Run pytest to the end."""
    done = subprocess.run(
        command(directory, report, *args),
        cwd=directory,
        env=env or environment(),
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=preexec,
        check=False,
    )
    return Run(done.returncode, done.stdout + done.stderr)


def journal_entries(report: Path) -> list[tuple[str | None, tuple[int, int, int], bool]]:
    """``(run id, (row, col, k), errored)`` of every rollout line journaled under ``report``."""
    found = []
    for path in sorted(report.glob("*.journal/*.jsonl")):
        journal = read_journal_file(path)
        for entry in journal.entries:
            record = entry.record
            if record.cell is not None and record.k is not None:
                found.append((journal.run, (*record.cell, record.k), record.is_error))
    return found


def run_and_kill(
    directory: Path, report: Path, fraction: float, *args: str, env: dict[str, str] | None = None
) -> int:
    """Start the run, SIGKILL its whole process group once ``fraction`` of the rollouts are
    journaled; returns how many were journaled at the kill."""
    process = subprocess.Popen(
        command(directory, report, *args),
        cwd=directory,
        env=env or environment(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    target = max(1, round(fraction * TOTAL))
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and process.poll() is None:
            if len(journal_entries(report)) >= target:
                break
            time.sleep(0.005)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    return len(journal_entries(report))


def rollout_log(report: Path) -> list[dict[str, Any]]:
    """The body of the rollout log (header dropped)."""
    paths = list(report.glob("*.rollouts.jsonl"))
    if not paths:
        return []
    lines = paths[0].read_text().splitlines()
    return [json.loads(line) for line in lines[1:] if line.strip()]


def cell_table(report: Path) -> dict[tuple[int, int], tuple[int, int, int]]:
    """``(row, col) -> (n, failures, n_errors)`` from the report JSON."""
    paths = list(report.glob("*.report.json"))
    if not paths:
        return {}
    cells = json.loads(paths[0].read_text())["cells"]
    return {(c["row"], c["col"]): (c["n"], c["failures"], c.get("n_errors", 0)) for c in cells}


def lost(report: Path) -> int:
    """Rollouts of the test in neither the results nor the errors of the final rollout log."""
    seen = {(r["cell"][0], r["cell"][1], r["k"]) for r in rollout_log(report) if "k" in r}
    return TOTAL - len(
        seen & {(r, c, k) for r in range(GRID) for c in range(GRID) for k in range(K)}
    )


def redone(report: Path, before: Sequence[tuple[str | None, tuple[int, int, int], bool]]) -> int:
    """Rollouts finished (not errored) and journaled in ``before`` that ran again after it."""
    finished = {slot for _, slot, errored in before if not errored}
    old_runs = {run_id for run_id, _, _ in before}
    again = [slot for run_id, slot, _ in journal_entries(report) if run_id not in old_runs]
    return sum(slot in finished for slot in again)


def without_cells(log: list[dict[str, Any]], cells: set[tuple[int, int]]) -> list[dict[str, Any]]:
    """The log minus the rollouts of ``cells``."""
    return [r for r in log if tuple(r["cell"]) not in cells]


@dataclass(frozen=True)
class FaultOutcome:
    """What one fault did to a run.

    Attributes
    ----------
    fault : str
        Which fault.
    runs : int
        pytest runs it took (the faulty one, and a resume where one was needed).
    survived : bool
        The scenario's own criterion held (see each scenario).
    lost : int
        Rollouts in neither the results nor the errors at the end.
    redone : int
        Finished, journaled rollouts that ran again.
    note : str
        What happened, in a few words.
    """

    fault: str
    runs: int
    survived: bool
    lost: int
    redone: int
    note: str = ""


def baseline(work: Path, *, remote: bool = False) -> Path:
    """An uninterrupted run of the synthetic test (its report folder)."""
    directory = work / ("project-remote" if remote else "project")
    write_project(directory, remote=remote)
    report = work / ("baseline-remote" if remote else "baseline")
    if not (report / "test_synthetic_pbs__test_policy.report.json").is_file():
        result = run(directory, report, "-p", "no:xdist")
        if not rollout_log(report):
            raise AssertionError(f"the baseline run wrote no rollout log:\n{result.output}")
    return report


def kill_and_resume(work: Path, fraction: float, *xdist: str) -> FaultOutcome:
    """SIGKILL the whole run at ``fraction`` of its rollouts, then resume: survived when the
    resumed log equals the uninterrupted run's and no journaled rollout ran again."""
    reference = baseline(work)
    directory = work / "project"
    report = work / f"kill-{round(fraction * 100)}{'-'.join(xdist)}"
    env = environment(PBS_ROLLOUT_DELAY="0.01")
    at_kill = run_and_kill(directory, report, fraction, *(xdist or ("-p", "no:xdist")), env=env)
    before = journal_entries(report)
    resumed = run(directory, report, *(xdist or ("-p", "no:xdist")), "--pbs-resume")
    same = rollout_log(report) == rollout_log(reference) and cell_table(report) == cell_table(
        reference
    )
    return FaultOutcome(
        f"SIGKILL of the run at {round(fraction * 100)}%"
        + (f" ({' '.join(xdist)})" if xdist else ""),
        2,
        same and resumed.returncode in (0, 1),
        lost(report),
        redone(report, before),
        f"{at_kill} of {TOTAL} journaled at the kill",
    )


def worker_abort(work: Path) -> FaultOutcome:
    """``os.abort()`` in one cell under ``-n 2``: survived when that cell's rollouts are all
    errors (finished ones kept) naming the crash and every other cell equals the baseline."""
    reference = baseline(work)
    directory = work / "project"
    report = work / "abort"
    result = run(directory, report, "-n", "2", env=environment(PBS_FAULT="abort"))
    log = rollout_log(report)
    mine = [r for r in log if tuple(r["cell"]) == FAULT_CELL]
    others_same = without_cells(log, {FAULT_CELL}) == without_cells(
        rollout_log(reference), {FAULT_CELL}
    )
    crashed = [r for r in mine if "crashed" in str(r.get("error", ""))]
    kept = [r for r in mine if r.get("error") is None]
    reference_mine = [r for r in rollout_log(reference) if tuple(r["cell"]) == FAULT_CELL]
    survived = (
        others_same
        and len(mine) == K
        and len(crashed) == K - 2
        and kept == reference_mine[:2]
        and "SIGABRT" in str(crashed[0].get("error") if crashed else "")
    )
    return FaultOutcome(
        "worker abort (-n 2)",
        1,
        survived,
        lost(report),
        0,
        f"{len(crashed)} crash errors, {len(kept)} finished kept; exit {result.returncode}",
    )


def hung_rollout(work: Path) -> FaultOutcome:
    """One rollout hangs forever: with ``--pbs-rollout-timeout=0.5`` it is an error, every
    other rollout equals the baseline, and ``--pbs-max-error-rate=0.01`` fails the session."""
    reference = baseline(work)
    directory = work / "project"
    report = work / "hang"
    started = time.monotonic()
    result = run(
        directory,
        report,
        "-p",
        "no:xdist",
        "--pbs-rollout-timeout=0.5",
        "--pbs-max-error-rate=0.01",
        env=environment(PBS_FAULT="hang"),
        timeout=60,
    )
    wall = time.monotonic() - started
    log = rollout_log(report)
    errors = [r for r in log if r.get("error")]
    expected = [
        r for r in rollout_log(reference) if not (tuple(r["cell"]) == FAULT_CELL and r["k"] == 1)
    ]
    # 1 error in 80 rollouts is above --pbs-max-error-rate=0.01: the session fails for it
    gate = "error rate 0.0125 (1 of 80 rollouts ended in an error) > max_error_rate = 0.01"
    survived = (
        len(errors) == 1
        and "RolloutTimeout" in errors[0]["error"]
        and result.returncode == 1
        and gate in " ".join(result.output.split())
        and [r for r in log if not r.get("error")] == expected
    )
    return FaultOutcome(
        "hung rollout (--pbs-rollout-timeout=0.5)",
        1,
        survived,
        lost(report),
        0,
        f"1 timeout error, run took {wall:.1f} s; exit {result.returncode}",
    )


def remote_drop(work: Path) -> FaultOutcome:
    """The loopback policy server goes down for one cell and comes back: that cell's rollouts
    are errors naming the server's address, the others equal the uninterrupted remote run."""
    reference = baseline(work, remote=True)
    directory = work / "project-remote"
    report = work / "server-drop"
    result = run(directory, report, "-p", "no:xdist", env=environment(PBS_FAULT="server-drop"))
    log = rollout_log(report)
    mine = [r for r in log if tuple(r["cell"]) == FAULT_CELL]
    named = [r for r in mine if "ws://127.0.0.1:" in str(r.get("error", ""))]
    others_same = without_cells(log, {FAULT_CELL}) == without_cells(
        rollout_log(reference), {FAULT_CELL}
    )
    return FaultOutcome(
        "remote policy server drops for one cell",
        1,
        others_same and len(named) == K,
        lost(report),
        0,
        f"{len(named)} errors with the server address; exit {result.returncode}",
    )


def torn_line(work: Path) -> FaultOutcome:
    """The journal's last line is cut mid-write: a resume drops it and runs that rollout only."""
    reference = baseline(work)
    directory = work / "project"
    report = work / "torn"
    run(directory, report, "-p", "no:xdist")
    (path,) = report.glob("*.journal/*.jsonl")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 25])  # the kill came 25 bytes before the line's end
    before = journal_entries(report)
    run(directory, report, "-p", "no:xdist", "--pbs-resume")
    again = len(journal_entries(report)) - len(before)
    same = rollout_log(report) == rollout_log(reference)
    return FaultOutcome(
        "torn last journal line",
        2,
        same and again == 1,
        lost(report),
        redone(report, before),
        f"{TOTAL - len(before)} torn, {again} rollout run again",
    )


def readonly_report_dir(work: Path) -> FaultOutcome:
    """An unwritable ``--pbs-report``: a usage error naming it before any rollout runs."""
    directory = work / "project"
    write_project(directory)
    blocker = work / "not-a-dir"
    blocker.write_text("a file where the report directory should be\n")
    report = blocker / "report"
    result = run(directory, report, "-p", "no:xdist")
    survived = (
        result.returncode == 4
        and "is not writable" in result.output
        and str(report) in result.output
    )
    return FaultOutcome(
        "unwritable report directory", 1, survived, 0, 0, "usage error before any rollout"
    )


def limit_file_size(limit: int) -> Callable[[], None]:
    """A ``preexec_fn``: files may grow to ``limit`` bytes (writes past it fail with EFBIG,
    as on a full disk) and ``SIGXFSZ`` is ignored so the write fails instead of killing."""

    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


def full_disk(work: Path) -> FaultOutcome:
    """The disk fills mid-run (a 6 kB file-size limit): a clear error, the journal so far
    intact (every line parses), and a resume without the limit finishes the run."""
    reference = baseline(work)
    directory = work / "project"
    report = work / "full-disk"
    result = run(directory, report, "-p", "no:xdist", preexec=limit_file_size(6000))
    journals = [read_journal_file(p) for p in report.glob("*.journal/*.jsonl")]
    intact = bool(journals) and all(j.torn == 0 for j in journals)
    before = journal_entries(report)
    run(directory, report, "-p", "no:xdist", "--pbs-resume")
    survived = (
        result.returncode == 4
        and "cannot append to the rollout journal" in result.output
        and intact
        and rollout_log(report) == rollout_log(reference)
    )
    return FaultOutcome(
        "full disk mid-run (RLIMIT_FSIZE), then resume",
        2,
        survived,
        lost(report),
        redone(report, before),
        f"{len(before)} journaled before the limit, journal intact: {intact}",
    )


SCENARIOS: dict[str, Callable[[Path], FaultOutcome]] = {
    "kill-10": lambda w: kill_and_resume(w, 0.1),
    "kill-50": lambda w: kill_and_resume(w, 0.5, "-n", "2"),
    "kill-90": lambda w: kill_and_resume(w, 0.9),
    "worker-abort": worker_abort,
    "hung-rollout": hung_rollout,
    "server-drop": remote_drop,
    "torn-line": torn_line,
    "readonly-dir": readonly_report_dir,
    "full-disk": full_disk,
}
