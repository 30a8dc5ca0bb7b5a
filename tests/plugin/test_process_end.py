"""How a pbs run's processes end: xdist workers exit during the controller's session end, and
every process skips the interpreter's last collections at exit."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

FLAT_TEST = """
import numpy as np
import pytest

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=3, k=4)
def test_policy(pbs_cell):
    for position in pbs_cell.positions:
        rng = np.random.default_rng(position.seed)
        pbs_cell.record(position, failed=bool(rng.random() < 0.2))
"""

# Each worker writes its pid; pytest-xdist's teardown of the workers (which its own
# sessionfinish calls, after every other plugin's) says from which thread it runs, how many
# workers it still has, and how many worker processes still exist (a reaped one does not).
WORKERS_SEEN_CONFTEST = """
import os
import threading
from pathlib import Path

from xdist.workermanage import NodeManager

def pytest_configure(config):
    if hasattr(config, "workerinput"):
        Path("pids").mkdir(exist_ok=True)
        Path("pids", str(os.getpid())).touch()

def _alive():
    alive = 0
    for entry in Path("pids").iterdir():
        try:
            os.kill(int(entry.name), 0)
        except ProcessLookupError:
            continue
        alive += 1
    return alive

_teardown = NodeManager.teardown_nodes

def _seen_teardown(self):
    print(f"\\nteardown in {threading.current_thread().name}: {len(self.group)} workers, "
          f"{_alive()} processes", flush=True)
    _teardown(self)

NodeManager.teardown_nodes = _seen_teardown
"""


def test_xdist_workers_exit_during_the_session_end(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_flat=FLAT_TEST)
    pytester.makeconftest(WORKERS_SEEN_CONFTEST)
    result = pytester.runpytest_subprocess("-n", "2", "-s", f"--pbs-report={pytester.path}/r")
    result.assert_outcomes(passed=9)
    result.stdout.fnmatch_lines(
        [
            "*teardown in pbs-release-xdist-workers: 2 workers, 2 processes*",
            "*teardown in MainThread: 0 workers, 0 processes*",
        ]
    )
    assert list((pytester.path / "r").glob("*.report.json")), "the reports must still be written"


def test_without_pbs_tests_xdist_tears_its_workers_down_itself(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_plain="def test_a():\n    pass\n")
    pytester.makeconftest(WORKERS_SEEN_CONFTEST)
    result = pytester.runpytest_subprocess("-n", "2", "-s")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["*teardown in MainThread: 2 workers, 2 processes*"])
    result.stdout.no_fnmatch_line("*pbs-release-xdist-workers*")


def test_the_exit_hook_freezes_the_heap_after_the_later_hooks() -> None:
    # atexit runs last-registered first: a hook registered before ours runs after the freeze
    # and sees the objects frozen; registering twice adds no second hook
    code = (
        "import atexit, gc\n"
        "atexit.register(lambda: print('frozen at exit:', gc.get_freeze_count() > 0))\n"
        "from pytest_pbs.core.lifetime import skip_collections_at_exit\n"
        "before = atexit._ncallbacks()\n"
        "skip_collections_at_exit()\n"
        "skip_collections_at_exit()\n"
        "added = atexit._ncallbacks() - before\n"
        "print('hooks:', added, 'frozen now:', gc.get_freeze_count() > 0)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    ).stdout.splitlines()
    assert out == ["hooks: 1 frozen now: False", "frozen at exit: True"]
