"""The rollout journal: every finished rollout on disk as soon as it is recorded, for resume and
crash recovery.

Layout: ``<root>/<stem>.journal/<worker>-<pid>.jsonl``, one file per test and writing process
(``main`` without xdist, ``gw0``, ``gw1``... under it). One writer per file is why two workers
never corrupt each other's lines: an ``O_APPEND`` single file would be atomic per line only on a
local filesystem and only for writes below the pipe buffer size, and a rollout line with large
extra fields can exceed it. Each line is one JSON object written with a single ``os.write``
and ``fsync``-ed before :meth:`CellJournal.append` returns:

- ``{"header": {"test", "run", "worker", "pid", "settings": {...}}}`` (first line);
- ``{"plan": {"cell": [r, c], "arm", "stage", "positions": [[x, y, seed, k], ...]}}`` when a
  cell draws its positions (what a crash leaves unfinished is the plan minus the rollouts);
- ``{"rollout": {...record...}, "arm", "stage", "scene", "policy"}`` per finished rollout, with
  the scene and policy labels the test attached, so a resume in another scene or with another
  policy is refused.

A resume reuses the journals of the latest run only, and of the runs it continued
(:mod:`pytest_pbs.run.lineage`); a symbolic link where a journal folder or file would be is
refused, never followed.

Reading (:mod:`pytest_pbs.run.journal_files`: :func:`read_journal_file`, :func:`read_journal`,
:func:`resumable`; here :func:`crash_payload`) is separate from writing (:class:`JournalWriter`,
:class:`CellJournal`): a torn last line (the run was killed mid-write) or any line that does not
parse is dropped, and that rollout is simply run again on resume. Errored rollouts are never
reused: a resume runs them again (the set-up may have been fixed in between).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.seeding import Position
from pytest_pbs.run.journal_files import (
    SETTINGS_CHECKED,
    JournalError,
    JournalFile,
    JournalMismatch,
    check_settings,
    header_settings_of,
    journal_dir,
    journal_headers,
    json_int,
    label_mismatch,
    read_journal,
    read_journal_file,
    resumable,
)
from pytest_pbs.run.lineage import (
    RunLineage,
    name_latest,
    refuse_link,
    start_lineage,
    worker_lineage,
)

__all__ = [
    "SETTINGS_CHECKED",
    "CellJournal",
    "JournalError",
    "JournalFile",
    "JournalMismatch",
    "JournalWriter",
    "check_settings",
    "crash_payload",
    "header_settings_of",
    "journal_dir",
    "journal_headers",
    "read_journal",
    "read_journal_file",
    "resumable",
]


class JournalWriter:
    """Appends lines to one journal file, each flushed and ``fsync``-ed before returning.

    A write that fails part-way (full disk, file-size limit) is cut back to the last whole line,
    so the journal written so far stays intact, and :class:`JournalError` says what happened.
    """

    def __init__(self, path: Path, header: Mapping[str, object]) -> None:
        self.path = path
        flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
        try:
            refuse_link(path.parent, "the journal folder")
            path.parent.mkdir(parents=True, exist_ok=True)
            refuse_link(path, "the journal file")
            self._fd = os.open(path, flags, 0o644)
        except OSError as exc:
            raise JournalError(
                exc.errno, f"cannot create the rollout journal {path}: {exc.strerror or exc}"
            ) from None
        if os.fstat(self._fd).st_size > 0:
            # a reused process id: close a possibly torn last line before appending
            self._write(b"\n")
        self.write({"header": dict(header)})

    def _write(self, data: bytes) -> None:
        start = os.lseek(self._fd, 0, os.SEEK_END)
        try:
            view = memoryview(data)
            while view:
                written = os.write(self._fd, view)
                view = view[written:]
            os.fsync(self._fd)
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, start)
            hint = (
                "the disk is full or a file-size limit was reached"
                if exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
                else "the report directory is not writable"
            )
            raise JournalError(
                exc.errno,
                f"cannot append to the rollout journal {self.path}: "
                f"{exc.strerror} ({hint}); the journal up to the last rollout is intact, "
                "free space or choose another --pbs-report directory, then rerun with "
                "--pbs-resume",
            ) from None

    def write(self, obj: Mapping[str, object]) -> None:
        """Append one JSON line and ``fsync`` it."""
        self._write(json.dumps(obj, allow_nan=False, separators=(",", ":")).encode() + b"\n")

    def close(self) -> None:
        """Close the file."""
        with contextlib.suppress(OSError):
            os.close(self._fd)


@dataclass
class JournalContext:
    """Where and how this process journals (one per pytest process).

    Attributes
    ----------
    root : Path
        The report directory (or a session temporary folder under xdist without a report).
    run : str
        Id of this pytest run (the same in the controller and every worker).
    worker : str
        ``"main"`` or the xdist worker id.
    resume : bool
        Whether ``--pbs-resume`` was given.
    lineage : RunLineage
        The earlier runs a resume reuses: a resume is named the folder's latest run by the
        process that sees every report (``worker == "main"``) when its context is made, and
        its workers read it back; a fresh run names itself when it first journals
        (:mod:`pytest_pbs.run.lineage`).
    """

    root: Path
    run: str
    worker: str
    resume: bool
    writers: dict[str, JournalWriter] = field(default_factory=dict)
    old: dict[str, list[JournalFile]] = field(default_factory=dict)
    lineage: RunLineage = field(init=False)

    def __post_init__(self) -> None:
        if self.worker == "main":
            self.lineage = start_lineage(self.root, self.run, self.resume)
        else:
            self.lineage = worker_lineage(self.root, self.run)

    def _writer(self, key: str, settings: Mapping[str, object]) -> JournalWriter:
        if key not in self.writers:
            directory = journal_dir(self.root, key)
            try:
                refuse_link(directory, "the journal folder")
            except OSError as exc:
                raise JournalError(exc.errno, exc.strerror) from None
            if not self.resume:
                if not self.writers:  # this fresh run journals: it is the latest run now
                    name_latest(self.root, RunLineage(self.run, ()))
                for path in directory.glob("*.jsonl") if directory.is_dir() else ():
                    # a fresh run starts a fresh journal; a file without a header yet may be
                    # another worker's of this run, just created: it is left alone
                    old = read_journal_file(path).run
                    if old is not None and old != self.run:
                        path.unlink(missing_ok=True)
            header = {
                "test": key,
                "run": self.run,
                "worker": self.worker,
                "pid": os.getpid(),
                "settings": dict(settings),
            }
            path = directory / f"{self.worker}-{os.getpid()}.jsonl"
            self.writers[key] = JournalWriter(path, header)
        return self.writers[key]

    def previous(self, key: str) -> list[JournalFile]:
        """Journal files of ``key`` from earlier runs (only with ``--pbs-resume``)."""
        if not self.resume:
            return []
        if key not in self.old:
            directory = journal_dir(self.root, key)
            self.old[key] = read_journal(directory, lineage=self.lineage)
        return self.old[key]

    def cell(self, key: str, settings: Mapping[str, object], arm: str, stage: int) -> CellJournal:
        """The journal hooks of one cell item."""
        return CellJournal(self, key, dict(settings), arm, stage)

    def close(self) -> None:
        """Close every open journal file."""
        for writer in self.writers.values():
            writer.close()
        self.writers.clear()


@dataclass
class CellJournal:
    """What one :class:`~pytest_pbs.run.cell.PbsCell` calls: plan, append, and resume look-ups."""

    context: JournalContext
    key: str
    settings: dict[str, object]
    arm: str
    stage: int
    checked: set[tuple[str | None, str | None]] = field(default_factory=set)

    def plan(self, row: int, col: int, positions: Sequence[Position]) -> None:
        """Journal the positions the cell drew (before any of its rollouts runs)."""
        self.context._writer(self.key, self.settings).write(
            {
                "plan": {
                    "cell": [row, col],
                    "arm": self.arm,
                    "stage": self.stage,
                    "positions": [[p.x, p.y, p.seed, p.k] for p in positions],
                }
            }
        )

    def append(self, record: RolloutRecord, labels: Mapping[str, str]) -> None:
        """Journal one finished rollout with the cell's scene and policy labels (flushed to
        disk before returning)."""
        line = {"rollout": record.to_json(), "arm": self.arm, "stage": self.stage}
        line.update(scene=labels.get("scene"), policy=labels.get("policy"))
        self.context._writer(self.key, self.settings).write(line)

    def reusable(
        self, row: int, col: int, positions: Sequence[Position]
    ) -> dict[int, RolloutRecord]:
        """Rollouts of earlier runs this cell reuses (empty without ``--pbs-resume``)."""
        return resumable(
            self.context.previous(self.key), self.key, self.arm, self.stage, row, col, positions
        )

    def journaled_seeds(self, row: int, col: int, arm: str) -> set[int]:
        """Seeds of the finished rollouts of cell ``(row, col)``, arm ``arm``, a resume reuses
        (another cell item's, for an executor that plans every cell of the test at once)."""
        return {
            entry.record.seed
            for journal in self.context.previous(self.key)
            if journal.test == self.key
            for entry in journal.entries
            if entry.arm == arm
            and entry.stage == self.stage
            and entry.record.cell == (row, col)
            and entry.record.seed is not None
            and not entry.record.is_error
        }

    def resolve(self, settings: Mapping[str, object]) -> None:
        """The cell's settings, completed from its scene: journaled in the header from now on,
        and checked against the journals a resume reuses (as the plugin checks the rest at
        collection).

        Raises
        ------
        JournalMismatch
            When a reused journal was written with another workspace.
        """
        self.settings = dict(settings)
        for journal in self.context.previous(self.key):
            if journal.header is not None and journal.test == self.key:
                check_settings(journal.path, journal.header, self.settings)

    def check_labels(self, labels: Mapping[str, str]) -> None:
        """Refuse to resume a journal recorded in another scene or with another policy.

        Raises
        ------
        JournalMismatch
            Naming the journal file, the label and both values.
        """
        pair = (labels.get("scene"), labels.get("policy"))
        if pair in self.checked:
            return
        found = label_mismatch(self.context.previous(self.key), self.key, labels)
        if found is not None:
            path, name, journaled = found
            where = "in scene" if name == "scene" else "with policy"
            raise JournalMismatch(
                f"--pbs-resume: journal {path} was recorded {where} {journaled!r}, this run "
                f"labels {name} {labels.get(name)!r}; resume {where.split()[0]} the same "
                f"{name}, or run without --pbs-resume to start over"
            )
        self.checked.add(pair)


def crash_payload(
    files: Iterable[JournalFile],
    *,
    key: str,
    row: int,
    col: int,
    arm: str,
    run: str,
    worker: str,
    reason: str,
    settings: Mapping[str, object] | None = None,
    labels: Mapping[str, str] | None = None,
) -> dict[str, object] | None:
    """The payload of a cell whose worker died: what it finished, the rest as error outcomes.

    Parameters
    ----------
    files
        Journal files of the test (this run's and, on resume, those of the runs it continues).
    key, row, col, arm
        The cell item that was running.
    run, worker
        This run's id and the dead worker's id: its file holds the cell's plan and rollouts.
    reason
        The error text of the unfinished rollouts, e.g. ``"worker crashed (signal SIGSEGV)"``.
    settings, labels
        Fallbacks for the test's settings and labels (from its other cells' payloads).

    Returns
    -------
    dict or None
        A :class:`~pytest_pbs.run.cell.CellPayload`-shaped dict, or None when not even the test's
        settings are known (the cell is then reported missing).
    """
    files = [f for f in files if f.test == key]
    own = [f for f in files if f.run == run and f.header and f.header.get("worker") == worker]
    header_settings = next((header_settings_of(f.header) for f in own if f.header), None)
    settings = header_settings or (dict(settings) if settings is not None else None)
    if settings is None:
        return None
    stage, plan = _crashed_plan(own, arm, row, col)
    done, scene = _crashed_done(own, arm, stage, row, col)
    if plan is None:
        records = _centre_errors(settings, row, col, reason)
    else:
        older = [f for f in files if f.run != run]
        reused = resumable(older, key, arm, stage, row, col, plan)
        records = [
            done.get(p.k) or reused.get(p.k) or _error_at(p, row, col, stage, reason) for p in plan
        ]
    merged_labels = dict(labels or {})
    if scene is not None:
        merged_labels.setdefault("scene", scene)
    return _payload(key, row, col, arm, stage, settings, merged_labels, records)


def _payload(
    key: str,
    row: int,
    col: int,
    arm: str,
    stage: int,
    settings: Mapping[str, object],
    labels: Mapping[str, str],
    records: Sequence[RolloutRecord],
) -> dict[str, object]:
    return {
        "key": key,
        "row": row,
        "col": col,
        "settings": dict(settings),
        "arm": arm,
        "stage": stage,
        "labels": dict(labels),
        "feasible": True,
        "records": [r.to_json() for r in records],
        "top_view": None,
        "demo_draws": None,
    }


def _crashed_plan(
    own: Sequence[JournalFile], arm: str, row: int, col: int
) -> tuple[int, list[Position] | None]:
    """``(stage, positions)`` the crashed cell journaled (``(0, None)``: it drew none)."""
    stage, plan = 0, None
    for journal in own:
        for (p_arm, p_stage, p_row, p_col), positions in journal.plans.items():
            if (p_arm, p_row, p_col) == (arm, row, col):
                plan, stage = positions, p_stage
    return stage, plan


def _crashed_done(
    own: Sequence[JournalFile], arm: str, stage: int, row: int, col: int
) -> tuple[dict[int, RolloutRecord], str | None]:
    """The crashed cell's finished rollouts by ``k``, and its scene label."""
    done: dict[int, RolloutRecord] = {}
    scene: str | None = None
    for journal in own:
        for entry in journal.entries:
            r = entry.record
            if entry.arm == arm and entry.stage == stage and r.cell == (row, col):
                if r.k is not None:
                    done[r.k] = r
                scene = entry.scene or scene
    return done, scene


def _error_at(position: Position, row: int, col: int, stage: int, reason: str) -> RolloutRecord:
    return RolloutRecord(
        x=position.x,
        y=position.y,
        failed=False,
        seed=position.seed,
        cell=(row, col),
        k=position.k,
        error=reason,
        extra={"stage": stage} if stage else {},
    )


def _centre_errors(
    settings: Mapping[str, object], row: int, col: int, reason: str
) -> list[RolloutRecord]:
    """Crashed before drawing positions: K error outcomes at the cell centre."""
    from pytest_pbs.core.workspace import Grid, Workspace

    grid = Grid(Workspace.from_sequence(settings["workspace"]), json_int(settings["grid"]))
    xmin, xmax, ymin, ymax = grid.cell_bounds(row, col)
    return [
        RolloutRecord(
            x=(xmin + xmax) / 2,
            y=(ymin + ymax) / 2,
            failed=False,
            cell=(row, col),
            k=k,
            error=reason,
        )
        for k in range(json_int(settings["k"]))
    ]
