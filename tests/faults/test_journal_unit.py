"""The journal, the rollout deadline, the error-rate check and the weight-file rule, in process."""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.verdict import check_error_rate
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import PbsSettings, parse_session_float
from pytest_pbs.policies.weights import check_weight_files
from pytest_pbs.results.emit import report_stem
from pytest_pbs.results.evaluation import CellPayloads, evaluate
from pytest_pbs.run.cell import PbsCell
from pytest_pbs.run.deadline import RolloutDeadline, RolloutTimeout, rollout_deadline
from pytest_pbs.run.journal import (
    JournalContext,
    JournalMismatch,
    JournalWriter,
    check_settings,
    crash_payload,
    journal_dir,
    read_journal,
    read_journal_file,
)
from pytest_pbs.run.rollout import run_rollout

KEY = "tests/test_x.py::test_policy[a-b]"
SETTINGS = PbsSettings(Workspace(0.0, 1.0, 0.0, 1.0), grid=3, k=4, seed=5, permutations=0)


def _synthetic_outcome(position: Any) -> bool:
    """Test double: a Bernoulli outcome from the rollout's own seed."""
    return bool(np.random.default_rng(position.seed).random() < 0.4)


def _cell(context: JournalContext | None, row: int = 1, col: int = 2) -> PbsCell:
    cell = PbsCell(row, col, SETTINGS, KEY)
    if context is not None:
        cell.attach_journal(context.cell(KEY, SETTINGS.to_json(), "distractor", 0))
    cell.label(scene="synthetic_field")
    return cell


@pytest.mark.parametrize(
    "key", [KEY, "a/b/test_m.py::TestC::test_f", "test_z.py::test_q[<script>x</script>]"]
)
def test_journal_folder_is_named_after_the_report_stem(tmp_path: Path, key: str) -> None:
    assert journal_dir(tmp_path, key) == tmp_path / f"{report_stem(key)}.journal"


def test_resume_yields_only_missing_positions_and_merges_the_journaled(tmp_path: Path) -> None:
    full = _cell(None)
    for position in full.positions:
        full.record(position, failed=_synthetic_outcome(position))
    first = JournalContext(tmp_path, "run-1", "gw0", resume=False)
    interrupted = _cell(first)
    for position in interrupted.positions[:3]:
        interrupted.record(position, failed=_synthetic_outcome(position))
    first.close()

    JournalContext(tmp_path, "run-2", "main", resume=True)  # its controller names the run
    second = JournalContext(tmp_path, "run-2", "gw1", resume=True)
    resumed = _cell(second)
    missing = resumed.positions
    assert [p.k for p in missing] == [3]
    for position in missing:
        resumed.record(position, failed=_synthetic_outcome(position))
    second.close()
    key_of = lambda r: r["k"]  # noqa: E731
    assert sorted(resumed.payload()["records"], key=key_of) == full.payload()["records"]
    # a later resume finds everything journaled: nothing left to run
    JournalContext(tmp_path, "run-3", "main", resume=True)
    third = JournalContext(tmp_path, "run-3", "gw0", resume=True)
    done = _cell(third)
    assert done.positions == []
    assert len(done.payload()["records"]) == SETTINGS.k
    # a fresh run (no --pbs-resume) starts over and removes the old files
    fresh = JournalContext(tmp_path, "run-4", "main", resume=False)
    cell = _cell(fresh)
    assert len(cell.positions) == SETTINGS.k
    files = read_journal(journal_dir(tmp_path, KEY))
    assert [f.run for f in files] == ["run-4"]


def test_errored_rollouts_are_run_again_on_resume(tmp_path: Path) -> None:
    first = JournalContext(tmp_path, "run-1", "main", resume=False)
    cell = _cell(first)
    positions = cell.positions
    cell.record(positions[0], failed=False, error="RuntimeError: synthetic")
    cell.record(positions[1], failed=True)
    first.close()
    resumed = _cell(JournalContext(tmp_path, "run-2", "main", resume=True))
    assert [p.k for p in resumed.positions] == [0, 2, 3]


def test_torn_and_garbage_lines_are_dropped(tmp_path: Path) -> None:
    context = JournalContext(tmp_path, "run-1", "main", resume=False)
    cell = _cell(context)
    for position in cell.positions:
        cell.record(position, failed=False)
    context.close()
    (path,) = journal_dir(tmp_path, KEY).glob("*.jsonl")
    data = path.read_bytes()
    path.write_bytes(data[:-10])
    journal = read_journal_file(path)
    assert journal.torn == 1 and len(journal.entries) == SETTINGS.k - 1
    path.write_bytes(data + b"\x00\x00{not json\n")
    assert read_journal_file(path).torn == 1
    assert len(read_journal_file(path).entries) == SETTINGS.k


def test_a_reused_file_name_starts_on_a_fresh_line(tmp_path: Path) -> None:
    path = tmp_path / "gw0-1.jsonl"
    path.write_bytes(b'{"header": {"run": "old"}}\n{"rollout": {"x": 0.1, "y"')
    writer = JournalWriter(path, {"run": "new", "test": KEY})
    writer.write({"rollout": {"x": 0.5, "y": 0.5, "failed": True, "cell": [0, 0], "k": 0}})
    writer.close()
    journal = read_journal_file(path)
    assert journal.torn == 2  # the torn line and the second header
    assert [e.record.x for e in journal.entries] == [0.5]


def test_settings_mismatch_names_the_file(tmp_path: Path) -> None:
    header = {"settings": SETTINGS.to_json()}
    check_settings(tmp_path / "f.jsonl", header, SETTINGS.to_json())
    other = {**SETTINGS.to_json(), "grid": 4}
    with pytest.raises(JournalMismatch, match=r"f\.jsonl was written with grid = 3.*grid = 4"):
        check_settings(tmp_path / "f.jsonl", header, other)


def test_scene_mismatch_on_resume(tmp_path: Path) -> None:
    first = JournalContext(tmp_path, "run-1", "main", resume=False)
    cell = _cell(first)
    cell.record(cell.positions[0], failed=False)
    first.close()
    other = PbsCell(1, 2, SETTINGS, KEY)
    other.attach_journal(
        JournalContext(tmp_path, "run-2", "main", resume=True).cell(
            KEY, SETTINGS.to_json(), "distractor", 0
        )
    )
    other.label(scene="another_scene")
    with pytest.raises(JournalMismatch, match="recorded in scene 'synthetic_field'"):
        other.positions  # noqa: B018


def test_crash_payload_keeps_finished_and_errors_the_rest(tmp_path: Path) -> None:
    context = JournalContext(tmp_path, "run-1", "gw1", resume=False)
    cell = _cell(context)
    done = [cell.record(p, failed=_synthetic_outcome(p)) for p in cell.positions[:2]]
    context.close()
    files = read_journal(journal_dir(tmp_path, KEY))
    payload = crash_payload(
        files, key=KEY, row=1, col=2, arm="distractor", run="run-1", worker="gw1", reason="boom"
    )
    assert payload is not None
    records = [RolloutRecord.from_json(r, "payload") for r in payload["records"]]
    assert records[:2] == done
    assert [r.error for r in records[2:]] == ["boom", "boom"]
    assert [r.k for r in records] == [0, 1, 2, 3]
    assert payload["labels"]["scene"] == "synthetic_field"
    # another worker's crash, before it drew positions: K errors at the cell centre
    payload = crash_payload(
        files,
        key=KEY,
        row=0,
        col=0,
        arm="distractor",
        run="run-1",
        worker="gw7",
        reason="boom",
        settings=SETTINGS.to_json(),
    )
    assert payload is not None and len(payload["records"]) == SETTINGS.k
    assert {(r["x"], r["y"]) for r in payload["records"]} == {(1 / 6, 1 / 6)}
    assert (
        crash_payload(
            [], key=KEY, row=0, col=0, arm="distractor", run="r", worker="w", reason="boom"
        )
        is None
    )


_FSIZE_SCRIPT = """
import resource, signal, sys
from pathlib import Path
from pytest_pbs.run.journal import JournalError, JournalWriter
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (2000, 2000))
writer = JournalWriter(Path(sys.argv[1]), {"run": "r", "test": "t"})
try:
    for k in range(1000):
        writer.write({"rollout": {"x": 0.5, "y": 0.25, "failed": False, "k": k, "pad": "x" * 37}})
except JournalError as exc:
    print("ERROR", exc)
"""


def test_a_full_disk_is_a_clear_error_and_the_journal_stays_whole(tmp_path: Path) -> None:
    path = tmp_path / "j" / "main-1.jsonl"
    done = subprocess.run(
        [sys.executable, "-c", _FSIZE_SCRIPT, str(path)],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert "ERROR" in done.stdout and "File too large" in done.stdout, done
    assert "intact" in done.stdout and "--pbs-resume" in done.stdout
    data = path.read_bytes()
    assert data.endswith(b"\n") and len(data) <= 2000
    journal = read_journal_file(path)
    assert journal.torn == 0 and len(journal.entries) > 5
    assert [e.record.k for e in journal.entries] == list(range(len(journal.entries)))


def test_unwritable_journal_folder_is_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OSError, match="cannot create the rollout journal"):
        JournalWriter(blocker / "sub" / "main-1.jsonl", {})


# ---------------------------------------------------------------- error rate
def test_error_rate_check_against_brute_force() -> None:
    for n_errors, n_ok, rate in itertools.product(range(6), range(6), (0.0, 0.1, 0.25, 0.5, 1.0)):
        total = n_errors + n_ok
        expected_fail = total > 0 and n_errors * 1.0 > rate * total
        message = check_error_rate(n_errors, n_ok, rate)
        assert (message is not None) == expected_fail, (n_errors, n_ok, rate)
    assert check_error_rate(5, 0, None) is None


def _payload(row: int, col: int, records: list[RolloutRecord]) -> Any:
    return {
        "key": KEY,
        "row": row,
        "col": col,
        "settings": SETTINGS.to_json(),
        "arm": "distractor",
        "stage": 0,
        "labels": {},
        "feasible": True,
        "records": [r.to_json() for r in records],
        "top_view": None,
        "demo_draws": None,
    }


def test_evaluate_fails_a_run_with_too_many_errors_whatever_the_scan() -> None:
    cells = {}
    for row, col in itertools.product(range(3), range(3)):
        records = [
            RolloutRecord(
                0.1 + col / 3,
                0.1 + row / 3,
                False,
                cell=(row, col),
                k=k,
                error="RemotePolicyError: no policy server at ws://127.0.0.1:1" if k == 0 else None,
            )
            for k in range(4)
        ]
        cells[(row, col)] = _payload(row, col, records)
    payloads = CellPayloads(KEY, cells)
    failing = evaluate(payloads, max_error_rate=0.1)
    assert not failing.verdict.passed
    assert failing.verdict.reasons[0].startswith("error rate 0.2500 (9 of 36 rollouts")
    assert evaluate(payloads, max_error_rate=0.3).verdict.passed
    assert evaluate(payloads).verdict.passed


@pytest.mark.parametrize("value", ["-0.1", "1.5", "x", "nan"])
def test_bad_session_rates_are_refused(value: str) -> None:
    with pytest.raises(PbsInputError, match="--pbs-max-error-rate"):
        parse_session_float(value, "command-line option --pbs-max-error-rate", "x", rate=True)


def test_nonpositive_timeout_is_refused() -> None:
    with pytest.raises(PbsInputError, match="> 0 seconds"):
        parse_session_float("0", "command-line option --pbs-rollout-timeout", "t", rate=False)


# ---------------------------------------------------------------- deadline
class _Scene:
    """Test double: a scene with no physics."""

    horizon = 3

    def reset(self, xy: Any, seed: int) -> dict[str, Any]:
        return {"observation.state": np.zeros(2)}

    def step(self, action: Any) -> tuple[dict[str, Any], bool]:
        return {"observation.state": np.zeros(2)}, False

    def success(self) -> bool:
        return True


class _StubbornPolicy:
    """Test double: hangs and swallows every ``Exception`` (a naive retry loop)."""

    def reset(self) -> None:
        pass

    def select_action(self, observation: Any) -> Any:
        while True:
            try:
                time.sleep(10)
            except Exception:
                continue


def test_hung_rollout_is_an_error_after_the_limit() -> None:
    from pytest_pbs.run import deadline

    deadline.set_default_timeout(0.2)
    try:
        result = run_rollout(_Scene(), _StubbornPolicy(), (0.0, 0.0), seed=1)
    finally:
        deadline.set_default_timeout(None)
    assert result.error is not None and result.error.startswith("RolloutTimeout: rollout exceeded")
    assert not result.failed and not result.success
    assert signal.getsignal(signal.SIGALRM) in (signal.SIG_DFL, signal.default_int_handler, None)


def test_deadline_gives_back_an_earlier_timer() -> None:
    fired: list[int] = []
    previous = signal.signal(signal.SIGALRM, lambda *a: fired.append(1))
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.4)
        with rollout_deadline(5.0):
            time.sleep(0.05)
        left, _ = signal.getitimer(signal.ITIMER_REAL)
        assert 0 < left <= 0.4  # re-armed with the time it had left
        time.sleep(0.5)
        assert fired == [1]
        with pytest.raises(RolloutTimeout), rollout_deadline(0.05):
            time.sleep(1)
        deadline = RolloutDeadline(0.05)
        deadline.start()
        deadline.cancel()
        time.sleep(0.1)  # cancelled: nothing is raised
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# ---------------------------------------------------------------- weights
@pytest.mark.parametrize("name", ["adapter_model.bin", "model.pt", "weights.pth", "last.ckpt"])
def test_pickle_weights_are_refused_unless_allowed(tmp_path: Path, name: str) -> None:
    (tmp_path / name).write_bytes(b"\x80\x04not really a pickle")
    (tmp_path / "config.json").write_text(json.dumps({"type": "act"}))
    with pytest.raises(PbsInputError, match=f"pickle file.*{name}.*can run arbitrary code"):
        check_weight_files(tmp_path)
    check_weight_files(tmp_path, allow_pickle=True)
    (tmp_path / "model.safetensors").write_bytes(b"")
    check_weight_files(tmp_path)


def test_load_policy_refuses_a_pickle_adapter(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pytest_pbs.policies.lerobot_policy import load_policy
    from pytest_pbs.policies.weights import ALLOW_PICKLE_ENV

    (tmp_path / "adapter_config.json").write_text("{}")
    (tmp_path / "config.json").write_text(json.dumps({"type": "act"}))
    (tmp_path / "adapter_model.bin").write_bytes(b"")
    monkeypatch.delenv(ALLOW_PICKLE_ENV, raising=False)
    with pytest.raises(PbsInputError, match="allow_pickle=True"):
        load_policy(tmp_path)
    # allowed: the pickle rule passes, the next check (processors) speaks
    with pytest.raises(PbsInputError, match="pre/post-processors"):
        load_policy(tmp_path, allow_pickle=True)
    monkeypatch.setenv(ALLOW_PICKLE_ENV, "1")
    with pytest.raises(PbsInputError, match="pre/post-processors"):
        load_policy(tmp_path)
