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
- ``{"rollout": {...record...}, "arm", "stage", "scene"}`` per finished rollout, with the scene
  label the test attached, so a resume in another scene is refused.

Reading (:func:`read_journal_file`, :func:`read_journal`, :func:`resumable`,
:func:`crash_payload`) is separate from writing (:class:`JournalWriter`, :class:`CellJournal`):
a torn last line (the run was killed mid-write) or any line that does not parse is dropped, and
that rollout is simply run again on resume. Errored rollouts are never reused: a resume runs
them again (the set-up may have been fixed in between).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.seeding import Position
from pytest_pbs.errors import PbsInputError

__all__ = [
    "SETTINGS_CHECKED",
    "CellJournal",
    "JournalError",
    "JournalFile",
    "JournalMismatch",
    "JournalWriter",
    "check_settings",
    "crash_payload",
    "journal_dir",
    "journal_headers",
    "read_journal",
    "read_journal_file",
    "resumable",
]

SUFFIX = ".journal"
#: Settings a journal must share with the run that resumes it (else a usage error).
SETTINGS_CHECKED = ("workspace", "grid", "k", "seed", "strategy")

Cell = tuple[int, int]
#: ``(arm, stage, row, col, k)``: what identifies one rollout of a test within a run seed.
Slot = tuple[str, int, int, int, int]


class JournalMismatch(PbsInputError):
    """A journal written by a different run set-up (grid, workspace, seed, scene)."""


class JournalError(OSError):
    """The journal could not be written (unwritable directory, full disk, size limit)."""


def journal_dir(root: Path, key: str) -> Path:
    """The journal folder of test ``key`` under ``root`` (the report directory): named after
    the report files' stem (:func:`pytest_pbs.results.emit.report_stem`, which sits above this room,
    hence the same rule spelled here; a unit test keeps the two equal)."""
    path, _, name = key.partition("::")
    module = Path(path).name.removesuffix(".py")
    stem = f"{module}__{name.replace('::', '__')}" if name else module
    return root / (re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).strip("_") + SUFFIX)


@dataclass(frozen=True)
class JournalEntry:
    """One journaled rollout and where it belongs.

    Attributes
    ----------
    record : RolloutRecord
        The rollout as recorded.
    arm : str
        ``"distractor"`` or ``"control"``.
    stage : int
        Stage of a multi-stage strategy.
    scene : str or None
        The scene label of the cell when it was recorded.
    """

    record: RolloutRecord
    arm: str
    stage: int
    scene: str | None


@dataclass(frozen=True)
class JournalFile:
    """What one journal file holds (read back, torn lines dropped).

    Attributes
    ----------
    path : Path
        The file.
    header : dict or None
        Its header (None: the file is empty or its header is torn).
    plans : dict
        ``(arm, stage, row, col) -> positions`` drawn by each cell started in it.
    entries : tuple of JournalEntry
        The rollouts, in order.
    torn : int
        Lines dropped because they did not parse.
    """

    path: Path
    header: dict[str, Any] | None
    plans: dict[tuple[str, int, int, int], list[Position]] = field(default_factory=dict)
    entries: tuple[JournalEntry, ...] = ()
    torn: int = 0

    @property
    def run(self) -> str | None:
        """Id of the pytest run that wrote it."""
        return None if self.header is None else self.header.get("run")

    @property
    def test(self) -> str | None:
        """Test key the file belongs to."""
        return None if self.header is None else self.header.get("test")


def _position(obj: Sequence[Any], row: int, col: int) -> Position:
    x, y, seed, k = obj
    return Position(float(x), float(y), int(seed), int(k), row, col)


def read_journal_file(path: Path) -> JournalFile:
    """Read one journal file; unparsable lines (a torn last line) are counted and dropped."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return JournalFile(path, None)
    header: dict[str, Any] | None = None
    plans: dict[tuple[str, int, int, int], list[Position]] = {}
    entries: list[JournalEntry] = []
    torn = 0
    for number, raw in enumerate(data.split(b"\n")):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
            if number == 0 and "header" in obj:
                header = dict(obj["header"])
            elif "plan" in obj:
                plan = obj["plan"]
                row, col = (int(v) for v in plan["cell"])
                slot = (str(plan["arm"]), int(plan["stage"]), row, col)
                plans[slot] = [_position(p, row, col) for p in plan["positions"]]
            elif "rollout" in obj:
                record = RolloutRecord.from_json(obj["rollout"], f"{path} line {number + 1}")
                scene = obj.get("scene")
                entries.append(
                    JournalEntry(
                        record,
                        str(obj.get("arm", "distractor")),
                        int(obj.get("stage", 0)),
                        None if scene is None else str(scene),
                    )
                )
            else:
                torn += 1
        except (ValueError, TypeError, KeyError, PbsInputError):
            torn += 1
    return JournalFile(path, header, plans, tuple(entries), torn)


def read_journal(directory: Path, *, exclude_run: str | None = None) -> list[JournalFile]:
    """Every journal file of one test's journal folder (none if it does not exist).

    Parameters
    ----------
    directory
        A folder from :func:`journal_dir`.
    exclude_run
        Skip the files written by this run id (the run reading them).
    """
    if not directory.is_dir():
        return []
    files = [read_journal_file(p) for p in sorted(directory.glob("*.jsonl"))]
    return [f for f in files if exclude_run is None or f.run != exclude_run]


def journal_headers(root: Path, definition: str) -> list[tuple[Path, dict[str, Any]]]:
    """Headers of every journal file under ``root`` of the test function ``definition``
    (its node id without parameters), parametrised variants included."""
    found: list[tuple[Path, dict[str, Any]]] = []
    for path in sorted(root.glob(f"*{SUFFIX}/*.jsonl")):
        try:
            with path.open("rb") as handle:
                first = handle.readline()
            header = json.loads(first)["header"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        test = str(header.get("test", ""))
        if test == definition or test.startswith(definition + "["):
            found.append((path, header))
    return found


def check_settings(path: Path, header: Mapping[str, Any], settings: Mapping[str, Any]) -> None:
    """Refuse a journal whose grid, workspace, K, seed or strategy differ from this run's.

    Raises
    ------
    JournalMismatch
        Naming the file, the field, both values and how to go on.
    """
    journaled = header.get("settings", {})
    for name in SETTINGS_CHECKED:
        if journaled.get(name) != settings.get(name):
            raise JournalMismatch(
                f"--pbs-resume: journal {path} was written with {name} = "
                f"{journaled.get(name)!r}, this run has {name} = {settings.get(name)!r}; "
                "resume with the same settings, or run without --pbs-resume to start over "
                "(that removes the old journal)"
            )


def _same_position(a: RolloutRecord, b: Position) -> bool:
    return a.seed == b.seed and a.x == b.x and a.y == b.y


def resumable(
    files: Iterable[JournalFile],
    key: str,
    arm: str,
    stage: int,
    row: int,
    col: int,
    positions: Sequence[Position],
) -> dict[int, RolloutRecord]:
    """Journaled rollouts of one cell that a resume reuses, by position index ``k``.

    A rollout is reused when the test, arm, stage, cell and ``k`` match and its seed and
    position are those of this run's position ``k``; errored rollouts are not reused.
    """
    wanted = {p.k: p for p in positions}
    found: dict[int, RolloutRecord] = {}
    for journal in files:
        if journal.test != key:
            continue
        for entry in journal.entries:
            record = entry.record
            if (
                entry.arm != arm
                or entry.stage != stage
                or record.cell != (row, col)
                or record.k is None
                or record.is_error
            ):
                continue
            position = wanted.get(record.k)
            if position is not None and _same_position(record, position):
                found[record.k] = record
    return found


def scene_mismatch(
    files: Iterable[JournalFile], key: str, scene: str | None
) -> tuple[Path, str] | None:
    """``(file, journaled scene)`` of the first journal of ``key`` labelled with another scene."""
    if scene is None:
        return None
    for journal in files:
        if journal.test != key:
            continue
        for entry in journal.entries:
            if entry.scene is not None and entry.scene != scene:
                return journal.path, entry.scene
    return None


class JournalWriter:
    """Appends lines to one journal file, each flushed and ``fsync``-ed before returning.

    A write that fails part-way (full disk, file-size limit) is cut back to the last whole line,
    so the journal written so far stays intact, and :class:`JournalError` says what happened.
    """

    def __init__(self, path: Path, header: Mapping[str, Any]) -> None:
        self.path = path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError as exc:
            raise JournalError(
                exc.errno, f"cannot create the rollout journal {path}: {exc.strerror}"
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

    def write(self, obj: Mapping[str, Any]) -> None:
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
    """

    root: Path
    run: str
    worker: str
    resume: bool
    writers: dict[str, JournalWriter] = field(default_factory=dict)
    old: dict[str, list[JournalFile]] = field(default_factory=dict)

    def _writer(self, key: str, settings: Mapping[str, Any]) -> JournalWriter:
        if key not in self.writers:
            directory = journal_dir(self.root, key)
            if not self.resume:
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
            self.old[key] = read_journal(journal_dir(self.root, key), exclude_run=self.run)
        return self.old[key]

    def cell(self, key: str, settings: Mapping[str, Any], arm: str, stage: int) -> CellJournal:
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
    settings: dict[str, Any]
    arm: str
    stage: int
    checked: set[str | None] = field(default_factory=set)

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

    def append(self, record: RolloutRecord, scene: str | None) -> None:
        """Journal one finished rollout (flushed to disk before returning)."""
        self.context._writer(self.key, self.settings).write(
            {"rollout": record.to_json(), "arm": self.arm, "stage": self.stage, "scene": scene}
        )

    def reusable(
        self, row: int, col: int, positions: Sequence[Position]
    ) -> dict[int, RolloutRecord]:
        """Rollouts of earlier runs this cell reuses (empty without ``--pbs-resume``)."""
        return resumable(
            self.context.previous(self.key), self.key, self.arm, self.stage, row, col, positions
        )

    def check_scene(self, scene: str | None) -> None:
        """Refuse to resume a journal recorded in another scene.

        Raises
        ------
        JournalMismatch
            Naming the journal file and both scene labels.
        """
        if scene in self.checked:
            return
        found = scene_mismatch(self.context.previous(self.key), self.key, scene)
        if found is not None:
            path, journaled = found
            raise JournalMismatch(
                f"--pbs-resume: journal {path} was recorded in scene {journaled!r}, this run "
                f"labels scene {scene!r}; resume in the same scene, or run without "
                "--pbs-resume to start over"
            )
        self.checked.add(scene)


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
    settings: Mapping[str, Any] | None = None,
    labels: Mapping[str, str] | None = None,
) -> dict[str, Any] | None:
    """The payload of a cell whose worker died: what it finished, the rest as error outcomes.

    Parameters
    ----------
    files
        Journal files of the test (this run's and, on resume, earlier runs').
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
    older = [f for f in files if f.run != run]
    header_settings = next((dict(f.header["settings"]) for f in own if f.header), None)
    settings = header_settings or (dict(settings) if settings is not None else None)
    if settings is None:
        return None
    stage = 0
    plan: list[Position] | None = None
    for journal in own:
        for (p_arm, p_stage, p_row, p_col), positions in journal.plans.items():
            if (p_arm, p_row, p_col) == (arm, row, col):
                plan, stage = positions, p_stage
    done: dict[int, RolloutRecord] = {}
    scene: str | None = None
    for journal in own:
        for entry in journal.entries:
            r = entry.record
            if entry.arm == arm and entry.stage == stage and r.cell == (row, col):
                if r.k is not None:
                    done[r.k] = r
                scene = entry.scene or scene
    records: list[RolloutRecord] = []
    if plan is not None:
        reused = resumable(older, key, arm, stage, row, col, plan)
        for position in plan:
            record = done.get(position.k) or reused.get(position.k)
            if record is None:
                record = RolloutRecord(
                    x=position.x,
                    y=position.y,
                    failed=False,
                    seed=position.seed,
                    cell=(row, col),
                    k=position.k,
                    error=reason,
                    extra={"stage": stage} if stage else {},
                )
            records.append(record)
    else:
        # crashed before drawing positions: K error outcomes at the cell centre
        from pytest_pbs.core.workspace import Grid, Workspace

        grid = Grid(Workspace.from_sequence(settings["workspace"]), int(settings["grid"]))
        xmin, xmax, ymin, ymax = grid.cell_bounds(row, col)
        records = [
            RolloutRecord(
                x=(xmin + xmax) / 2,
                y=(ymin + ymax) / 2,
                failed=False,
                cell=(row, col),
                k=k,
                error=reason,
            )
            for k in range(int(settings["k"]))
        ]
    merged_labels = dict(labels or {})
    if scene is not None:
        merged_labels.setdefault("scene", scene)
    return {
        "key": key,
        "row": row,
        "col": col,
        "settings": settings,
        "arm": arm,
        "stage": stage,
        "labels": merged_labels,
        "feasible": True,
        "records": [r.to_json() for r in records],
        "top_view": None,
        "demo_draws": None,
    }
