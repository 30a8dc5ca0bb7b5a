"""Resume continues the latest run only, checks the policy, refuses planted links and garbled
headers, and never re-runs journaled rollouts on an executor (in process, no simulator)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from pytest_pbs.core.files import exclusive_lock
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.options import PbsSettings
from pytest_pbs.run.cell import PbsCell
from pytest_pbs.run.executors import CellOutcome, CellWork
from pytest_pbs.run.journal import (
    JournalContext,
    JournalError,
    JournalMismatch,
    journal_dir,
    journal_headers,
    read_journal_file,
)
from pytest_pbs.run.lineage import MARKER

KEY = "tests/test_x.py::test_policy"
OTHER = "tests/test_x.py::test_other"
SETTINGS = PbsSettings(Workspace(0.0, 1.0, 0.0, 1.0), grid=2, k=4, seed=5, permutations=0)


def _cell(context: JournalContext, key: str = KEY, policy: str = "policy-A") -> PbsCell:
    cell = PbsCell(0, 1, SETTINGS, key)
    cell.attach_journal(context.cell(key, SETTINGS.to_json(), "distractor", 0))
    cell.label(scene="synthetic_field", policy=policy)
    return cell


def _record(cell: PbsCell, n: int, failed: bool) -> None:
    for position in cell.positions[:n]:
        cell.record(position, failed=failed)


def test_a_fresh_run_leaves_no_older_run_resumable(tmp_path: Path) -> None:
    # run 1 (policy A) finishes both tests; run 2 (fresh, policy B) is killed inside the first
    first = JournalContext(tmp_path, "run-1", "main", resume=False)
    _record(_cell(first), 4, failed=True)
    _record(_cell(first, OTHER), 4, failed=True)
    first.close()
    second = JournalContext(tmp_path, "run-2", "main", resume=False)
    _record(_cell(second, policy="policy-B"), 2, failed=False)
    second.close()
    resumed = JournalContext(tmp_path, "run-3", "main", resume=True)
    assert [p.k for p in _cell(resumed, policy="policy-B").positions] == [2, 3]
    # the test run 2 never reached: run 1's rollouts (policy A) are not mixed in
    assert len(_cell(resumed, OTHER, policy="policy-B").positions) == 4
    assert json.loads((tmp_path / MARKER).read_text()) == {
        "run": "run-3",
        "continues": ["run-2"],
    }


def test_a_run_that_journals_nothing_leaves_the_latest_run_resumable(tmp_path: Path) -> None:
    first = JournalContext(tmp_path, "run-1", "main", resume=False)
    _record(_cell(first), 2, failed=True)
    first.close()
    JournalContext(tmp_path, "run-2", "main", resume=False)  # --collect-only, or -k nothing
    resumed = JournalContext(tmp_path, "run-3", "main", resume=True)
    assert [p.k for p in _cell(resumed).positions] == [2, 3]


def test_a_resume_of_a_resume_continues_the_whole_chain(tmp_path: Path) -> None:
    first = JournalContext(tmp_path, "run-1", "main", resume=False)
    _record(_cell(first), 1, failed=True)
    first.close()
    second = JournalContext(tmp_path, "run-2", "main", resume=True)
    _record(_cell(second), 1, failed=True)  # position 1: position 0 came from run 1
    second.close()
    third = JournalContext(tmp_path, "run-3", "main", resume=True)
    cell = _cell(third)
    assert [p.k for p in cell.positions] == [2, 3]
    assert len(cell.records) == 2


def test_resume_with_another_policy_is_refused(tmp_path: Path) -> None:
    first = JournalContext(tmp_path, "run-1", "main", resume=False)
    _record(_cell(first), 2, failed=True)
    first.close()
    resumed = JournalContext(tmp_path, "run-2", "main", resume=True)
    with pytest.raises(JournalMismatch, match=r"with policy 'policy-A'.*policy 'policy-B'"):
        _cell(resumed, policy="policy-B").positions  # noqa: B018


def test_workers_read_the_lineage_their_controller_named(tmp_path: Path) -> None:
    first = JournalContext(tmp_path, "run-1", "main", resume=False)
    _record(_cell(first), 3, failed=True)
    first.close()
    JournalContext(tmp_path, "run-2", "main", resume=True)  # the controller
    worker = JournalContext(tmp_path, "run-2", "gw1", resume=True)
    assert [p.k for p in _cell(worker).positions] == [3]
    # a worker of a run the folder no longer names (a later run started there) reuses nothing
    stray = JournalContext(tmp_path, "run-0", "gw0", resume=True)
    assert len(_cell(stray).positions) == 4


def test_a_dropped_variants_journal_does_not_block_later_resumes(tmp_path: Path) -> None:
    dropped = f"{KEY}[c]"
    old = PbsSettings(Workspace(0.0, 1.0, 0.0, 1.0), grid=3, k=4, seed=5, permutations=0)
    first = JournalContext(tmp_path, "run-1", "main", resume=False)
    cell = PbsCell(0, 0, old, dropped)
    cell.attach_journal(first.cell(dropped, old.to_json(), "distractor", 0))
    _record(cell, 1, failed=True)
    first.close()
    JournalContext(tmp_path, "run-1b", "main", resume=True)  # a resume would check it
    assert [h["test"] for _, h in journal_headers(tmp_path, KEY)] == [dropped]
    # a fresh run without the variant (grid 2 now): its journal is never resumed again, so
    # its old settings no longer count
    second = JournalContext(tmp_path, "run-2", "main", resume=False)
    _record(_cell(second, f"{KEY}[a]"), 1, failed=True)
    second.close()
    JournalContext(tmp_path, "run-3", "main", resume=True)
    assert [h["test"] for _, h in journal_headers(tmp_path, KEY)] == [f"{KEY}[a]"]


def test_a_garbled_header_is_a_clear_error_on_resume(tmp_path: Path) -> None:
    folder = journal_dir(tmp_path, KEY)
    folder.mkdir()
    (folder / "main-1.jsonl").write_text('{"header": 5}\n')
    assert read_journal_file(folder / "main-1.jsonl").header is None
    with pytest.raises(JournalMismatch, match=r"main-1\.jsonl does not start with a pytest-pbs"):
        journal_headers(tmp_path, KEY)


def test_a_planted_journal_folder_link_is_refused(tmp_path: Path) -> None:
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "precious.jsonl").write_text("keep me\n")
    root = tmp_path / "report"
    root.mkdir()
    journal_dir(root, KEY).symlink_to(target)
    context = JournalContext(root, "run-1", "main", resume=False)
    with pytest.raises(JournalError, match="is a symbolic link"):
        _record(_cell(context), 1, failed=True)
    assert sorted(p.name for p in target.iterdir()) == ["precious.jsonl"]
    assert (target / "precious.jsonl").read_text() == "keep me\n"


def test_a_planted_journal_file_link_is_refused(tmp_path: Path) -> None:
    outside = tmp_path / "outside.txt"
    folder = journal_dir(tmp_path, KEY)
    folder.mkdir()
    (folder / f"main-{os.getpid()}.jsonl").symlink_to(outside)
    context = JournalContext(tmp_path, "run-1", "main", resume=False)
    with pytest.raises(JournalError, match="is a symbolic link"):
        _record(_cell(context), 1, failed=True)
    assert not outside.exists()


def test_a_planted_lock_link_is_refused(tmp_path: Path) -> None:
    outside = tmp_path / "outside" / "created-by-the-lock"
    outside.parent.mkdir()
    lock = tmp_path / ".test_x__test_policy.lock"
    lock.symlink_to(outside)
    with pytest.raises(OSError, match="is a symbolic link"), exclusive_lock(lock):
        pass
    assert not outside.exists()
    with exclusive_lock(tmp_path / ".plain.lock"):  # a plain lock file still works
        pass


class _RecordingExecutor:
    """Test double: an executor that runs nothing and remembers the work it was handed."""

    def __init__(self) -> None:
        self.planned: list[CellWork] = []

    def run_cell(self, work, scene, policy, horizon, batch, plan):  # type: ignore[no-untyped-def]
        from pytest_pbs.run.jobs import RolloutResult

        self.planned = list(plan(work.test_key))
        results = [
            RolloutResult(True, False, 1, None, 0.0, 0.0, 0.0, None, *job.xy, job.seed)  # type: ignore[misc]
            for job in work.jobs
        ]
        return CellOutcome(results, {"scene": "synthetic_field"}, None)


def test_an_executor_is_never_handed_journaled_rollouts_on_resume(tmp_path: Path) -> None:
    import functools

    first = JournalContext(tmp_path, "run-1", "main", resume=False)
    for col in (0, 1):
        done = PbsCell(0, col, SETTINGS, KEY)
        done.attach_journal(first.cell(KEY, SETTINGS.to_json(), "distractor", 0))
        done.label(scene="synthetic_field")
        _record(done, 3, failed=True)
    first.close()
    resumed = JournalContext(tmp_path, "run-2", "main", resume=True)
    cell = PbsCell(0, 1, SETTINGS, KEY)
    cell.attach_journal(resumed.cell(KEY, SETTINGS.to_json(), "distractor", 0))
    cell.label(scene="synthetic_field")
    executor = _RecordingExecutor()
    cell.executor = executor  # type: ignore[assignment]
    # the plan of every cell item, as the plugin makes it: cells without a journal attached
    cell.plan = lambda key: [PbsCell(0, c, SETTINGS, key).work() for c in (0, 1)]
    cell.run(functools.partial(dict), functools.partial(dict))
    assert [len(w.jobs) for w in executor.planned] == [1, 1]  # 3 of 4 journaled in each
    assert len(cell.records) == 4
