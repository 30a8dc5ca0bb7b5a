"""The rollout journal's files: their layout and lines, and reading them back.

See :mod:`pytest_pbs.run.journal` for the layout and the writers. Everything here reads:
one file (:func:`read_journal_file`: a torn line is dropped), a test's folder
(:func:`read_journal`: only the runs a resume may reuse), the headers a resume checks
(:func:`journal_headers`, :func:`check_settings`) and what a cell reuses (:func:`resumable`,
:func:`label_mismatch`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pytest_pbs.core.files import report_stem
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.seeding import Position
from pytest_pbs.errors import PbsInputError
from pytest_pbs.run.lineage import RunLineage, read_lineage

__all__ = [
    "SETTINGS_CHECKED",
    "SUFFIX",
    "JournalEntry",
    "JournalError",
    "JournalFile",
    "JournalMismatch",
    "check_settings",
    "header_settings_of",
    "journal_dir",
    "journal_headers",
    "json_int",
    "label_mismatch",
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
    the report files' stem (:func:`pytest_pbs.core.files.report_stem`)."""
    return root / (report_stem(key) + SUFFIX)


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
    scene, policy : str or None
        The scene and policy labels of the cell when it was recorded.
    """

    record: RolloutRecord
    arm: str
    stage: int
    scene: str | None
    policy: str | None = None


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
    header: dict[str, object] | None
    plans: dict[tuple[str, int, int, int], list[Position]] = field(default_factory=dict)
    entries: tuple[JournalEntry, ...] = ()
    torn: int = 0

    @property
    def run(self) -> str | None:
        """Id of the pytest run that wrote it."""
        return None if self.header is None else _str_or_none(self.header.get("run"))

    @property
    def test(self) -> str | None:
        """Test key the file belongs to."""
        return None if self.header is None else _str_or_none(self.header.get("test"))


def _position(obj: Sequence[float], row: int, col: int) -> Position:
    x, y, seed, k = obj
    return Position(float(x), float(y), int(seed), int(k), row, col)


def _str_or_none(value: object) -> str | None:
    """A header's ``test`` / ``run``: :func:`_header` made sure it is text where present."""
    return value if isinstance(value, str) else None


def header_settings_of(header: Mapping[str, object]) -> dict[str, object]:
    """A copy of a header's ``settings`` (an object wherever :func:`_header` kept it)."""
    settings = header.get("settings")
    return dict(settings) if isinstance(settings, Mapping) else {}


def json_int(value: object) -> int:
    """``int(value)`` of a number read back from JSON (a ``TypeError`` for anything else, as
    ``int`` raises for ``None`` or a list)."""
    if isinstance(value, (int, float, str)):
        return int(value)
    raise TypeError(f"expected a number, got {value!r}")


def _text(value: object) -> str | None:
    return None if value is None else str(value)


def _header(obj: object, *, complete: bool = False) -> dict[str, object] | None:
    """The header object of a journal's first line, or None when it is not one pytest-pbs
    writes: an object whose ``test`` and ``run`` are text and ``settings`` an object (each
    required with ``complete``, else where present)."""
    if not isinstance(obj, dict):
        return None
    kinds = {"test": str, "run": str, "settings": dict}
    for name, kind in kinds.items():
        if (complete or name in obj) and not isinstance(obj.get(name), kind):
            return None
    return dict(obj)


def _entry(obj: Mapping[str, object], where: str) -> JournalEntry:
    record = RolloutRecord.from_json(obj["rollout"], where)
    arm, stage = str(obj.get("arm", "distractor")), json_int(obj.get("stage", 0))
    return JournalEntry(record, arm, stage, _text(obj.get("scene")), _text(obj.get("policy")))


def read_journal_file(path: Path) -> JournalFile:
    """Read one journal file; unparsable lines (a torn last line) are counted and dropped, and
    so is a header that is not pytest-pbs's (the file's rollouts then belong to no run)."""
    if path.is_symlink():
        return JournalFile(path, None)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return JournalFile(path, None)
    header: dict[str, object] | None = None
    plans: dict[tuple[str, int, int, int], list[Position]] = {}
    entries: list[JournalEntry] = []
    torn = 0
    for number, raw in enumerate(data.split(b"\n")):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
            if number == 0 and "header" in obj:
                header = _header(obj["header"])
                torn += header is None
            elif "plan" in obj:
                plan = obj["plan"]
                row, col = (int(v) for v in plan["cell"])
                slot = (str(plan["arm"]), int(plan["stage"]), row, col)
                plans[slot] = [_position(p, row, col) for p in plan["positions"]]
            elif "rollout" in obj:
                entries.append(_entry(obj, f"{path} line {number + 1}"))
            else:
                torn += 1
        except (ValueError, TypeError, KeyError, PbsInputError):
            torn += 1
    return JournalFile(path, header, plans, tuple(entries), torn)


def read_journal(
    directory: Path, *, exclude_run: str | None = None, lineage: RunLineage | None = None
) -> list[JournalFile]:
    """The journal files of one test's journal folder a run may read (none if it does not exist).

    Parameters
    ----------
    directory
        A folder from :func:`journal_dir` (a symbolic link there is not followed: none).
    exclude_run
        Skip the files written by this run id (the run reading them).
    lineage
        Keep only the files of the runs it may reuse; default the lineage the report folder
        names (its latest run and the runs that one continued; every file when it names none).
    """
    if directory.is_symlink() or not directory.is_dir():
        return []
    files = [read_journal_file(p) for p in sorted(directory.glob("*.jsonl"))]
    if lineage is None:
        named = read_lineage(directory.parent)
        files = [f for f in files if named is None or f.run == named.run or named.reusable(f.run)]
    else:
        files = [f for f in files if lineage.reusable(f.run)]
    return [f for f in files if exclude_run is None or f.run != exclude_run]


def journal_headers(root: Path, definition: str) -> list[tuple[Path, dict[str, object]]]:
    """Headers of the journal files under ``root`` of the test function ``definition`` (its node
    id without parameters, parametrised variants included) that a resume of the latest run
    would reuse (see :mod:`pytest_pbs.run.lineage`).

    Raises
    ------
    JournalMismatch
        For a file whose first line is not a journal header pytest-pbs writes, naming it.
    """
    named = read_lineage(root)
    found: list[tuple[Path, dict[str, object]]] = []
    for path in sorted(root.glob(f"*{SUFFIX}/*.jsonl")):
        if path.is_symlink() or path.parent.is_symlink():
            continue
        try:
            with path.open("rb") as handle:
                first = handle.readline()
            obj = json.loads(first)
        except (OSError, ValueError):
            continue  # a torn first line: the file holds nothing
        header = _header(obj.get("header"), complete=True) if isinstance(obj, dict) else None
        if header is None:
            raise JournalMismatch(
                f"--pbs-resume: journal {path} does not start with a pytest-pbs journal header "
                f"(its first line is {first[:80].decode(errors='replace').strip()!r}); it was "
                "edited or not written by pytest-pbs: delete that file, then resume"
            )
        if named is not None and not named.reusable(_str_or_none(header["run"])):
            continue  # an older run's: never resumed
        test = str(header["test"])
        if test == definition or test.startswith(definition + "["):
            found.append((path, header))
    return found


def check_settings(
    path: Path, header: Mapping[str, object], settings: Mapping[str, object]
) -> None:
    """Refuse a journal whose grid, workspace, K, seed or strategy differ from this run's.

    Raises
    ------
    JournalMismatch
        Naming the file, the field, both values and how to go on.
    """
    journaled = header_settings_of(header)
    for name in SETTINGS_CHECKED:
        if name == "workspace" and settings.get(name) is None:
            continue  # the scene's: checked when pbs_cell.run takes it (CellJournal.resolve)
        if journaled.get(name) != settings.get(name):
            raise JournalMismatch(
                f"--pbs-resume: journal {path} was written with {name} = "
                f"{journaled.get(name)!r}, this run has {name} = {settings.get(name)!r}; "
                "resume with the same settings, or run without --pbs-resume to start over "
                "(a fresh run never resumes an older run's journal)"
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


def label_mismatch(
    files: Iterable[JournalFile], key: str, labels: Mapping[str, str]
) -> tuple[Path, str, str] | None:
    """``(file, label, journaled value)`` of the first journaled rollout of ``key`` whose scene
    or policy label differs from ``labels`` (a label either side left out is not compared)."""
    for journal in files:
        if journal.test != key:
            continue
        for entry in journal.entries:
            for name, journaled in (("scene", entry.scene), ("policy", entry.policy)):
                ours = labels.get(name)
                if journaled is not None and ours is not None and journaled != ours:
                    return journal.path, name, journaled
    return None
