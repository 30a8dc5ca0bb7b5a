"""A pytest plugin for the benchmarks: when each pytest process reached which phase.

``benchmarks/main_job.py --timeline`` loads it (``-p timeline_plugin``, this folder on
``PYTHONPATH``) in the controller and every pytest-xdist worker; with ``PBS_TIMELINE_DIR``
and ``PBS_TIMELINE_T0`` (the parent's ``time.time()`` at launch) set, each process appends
one JSON line per phase to ``<dir>/<process>.jsonl``: seconds since launch and the process's
own CPU seconds. Without those variables it does nothing.

Phases: ``loaded`` (pytest imported, plugins loading), ``configured``, ``collected``,
``first_test`` (setup of the first item), ``last_test_done`` (updated after every item),
``session_finish`` and ``session_finished`` (around every ``pytest_sessionfinish``: the
controller's analysis and reports, a worker's end-of-session hooks), ``workers_down``
(controller: pytest-xdist saw every worker exit), ``exit`` (``atexit``).
"""

from __future__ import annotations

import atexit
import json
import os
import resource
import time
from collections.abc import Generator
from pathlib import Path
from typing import Any

import pytest

_DIR = os.environ.get("PBS_TIMELINE_DIR")
_T0 = float(os.environ.get("PBS_TIMELINE_T0") or 0.0)
_PROCESS = os.environ.get("PYTEST_XDIST_WORKER", "controller")


def _mark(phase: str) -> None:
    if not _DIR:
        return
    usage = resource.getrusage(resource.RUSAGE_SELF)
    row = {
        "process": _PROCESS,
        "phase": phase,
        "t": round(time.time() - _T0, 3),
        "cpu": round(usage.ru_utime + usage.ru_stime, 3),
    }
    with open(Path(_DIR) / f"{_PROCESS}.jsonl", "a", encoding="utf-8") as log:
        log.write(json.dumps(row) + "\n")


_mark("loaded")
atexit.register(_mark, "exit")
_seen_first = False


def pytest_configure(config: pytest.Config) -> None:
    _mark("configured")
    if not _DIR or _PROCESS != "controller":
        return
    try:  # when pytest-xdist's controller has seen every worker exit
        from xdist.workermanage import NodeManager  # type: ignore[import-untyped]
    except ImportError:
        return
    teardown = NodeManager.teardown_nodes

    def timed_teardown(self: Any) -> None:
        teardown(self)
        _mark("workers_down")

    NodeManager.teardown_nodes = timed_teardown  # type: ignore[method-assign]


def pytest_collection_finish(session: pytest.Session) -> None:
    _mark("collected")


def pytest_runtest_setup(item: pytest.Item) -> None:
    global _seen_first
    if not _seen_first:
        _seen_first = True
        _mark("first_test")


def pytest_runtest_teardown(item: pytest.Item) -> None:
    _mark("last_test_done")


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_sessionfinish(session: pytest.Session) -> Generator[None, Any, Any]:
    _mark("session_finish")
    try:
        return (yield)
    finally:
        _mark("session_finished")


def summarize(folder: Path) -> list[dict[str, Any]]:
    """Per process: the first time of each phase (``last_test_done``: the last), and the CPU
    seconds at exit; the controller first, then the workers by name."""
    rows: list[dict[str, Any]] = []
    for path in sorted(folder.glob("*.jsonl")):
        phases: dict[str, Any] = {"process": path.stem}
        for line in path.read_text(encoding="utf-8").splitlines():
            mark = json.loads(line)
            if mark["phase"] == "last_test_done" or mark["phase"] not in phases:
                phases[mark["phase"]] = mark["t"]
            phases["cpu"] = mark["cpu"]
        rows.append(phases)
    rows.sort(key=lambda r: (r["process"] != "controller", r["process"]))
    return rows
