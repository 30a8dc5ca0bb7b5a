"""Writing files atomically and reading pytest-pbs JSON documents with validation.

Every file pytest-pbs writes goes through :func:`atomic_write_text`,
:func:`atomic_write_bytes` or (for names that must not be taken twice)
:func:`create_text_exclusively`: the content goes to a uniquely named temporary file in the target's
own directory, is flushed to disk, then replaces the target in one ``os.replace``. A reader
sees either the old file or the new one, two writers never share a temporary file, and a
failed write removes its temporary file and leaves the target as it was.

:func:`read_json_document` reads one report, demo-collection manifest or stored run, checks it
against its JSON Schema (``pytest_pbs/schemas/<kind>.schema.json``, draft 2020-12) and against
what a schema cannot say (cells inside the grid, no cell twice, file names that stay in the
document's folder: :mod:`pytest_pbs.core.confined`), and raises
:class:`~pytest_pbs.errors.PbsInputError` naming the file, the field and what was wrong.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import hashlib
import json
import os
import re
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Literal, Protocol, TypedDict, cast, overload

from pytest_pbs.core.confined import check_named_files
from pytest_pbs.errors import PbsInputError

if TYPE_CHECKING:
    from contextlib import AbstractContextManager

#: Kinds of document with a schema in ``pytest_pbs/schemas/``.
DocumentKind = Literal[
    "report",
    "manifest",
    "stored-run",
    "rollout-header",
    "rollout-record",
    "factors",
    "trial-plan",
    "real-results",
]


#: The longest file stem of a test's outputs: ``<stem>.stage12.rollouts.jsonl`` and the atomic
#: writers' temporary names stay well inside the 255 bytes a file name may have.
MAX_STEM = 160


def report_stem(key: str) -> str:
    """File stem for a test id: ``dir/test_mod.py::test_fn[x]`` -> ``test_mod__test_fn_x``.

    The stem of the report files, the rollout journal and the stage logs of one pbs test.
    Characters a file name cannot safely hold become ``_``; a stem longer than
    :data:`MAX_STEM` (a long parametrize id or factor level) keeps its first characters and
    ends with a hash of the whole id, so that it stays a valid, distinct file name.
    """
    path, _, name = key.partition("::")
    module = Path(path).name.removesuffix(".py")
    stem = f"{module}__{name.replace('::', '__')}" if name else module
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).strip("_")
    if len(stem) > MAX_STEM:
        digest = hashlib.sha1(key.encode("utf-8", "surrogatepass")).hexdigest()[:16]
        stem = f"{stem[: MAX_STEM - len(digest) - 1]}_{digest}"
    return stem


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: The process's umask, read once at import (``os.umask`` can only be read by setting it).
_UMASK = _read_umask()

_NOUN: dict[str, str] = {
    "report": "report JSON",
    "manifest": "demo-collection manifest",
    "stored-run": "stored run",
    "rollout-header": "rollout log header",
    "rollout-record": "rollout log line",
    "factors": "factors JSON",
    "trial-plan": "real-trial plan",
    "real-results": "real-trial results",
}


@overload
def atomic_writer(
    path: str | Path, mode: Literal["w"] = "w"
) -> AbstractContextManager[IO[str]]: ...
@overload
def atomic_writer(path: str | Path, mode: Literal["wb"]) -> AbstractContextManager[IO[bytes]]: ...
def atomic_writer(
    path: str | Path, mode: Literal["w", "wb"] = "w"
) -> AbstractContextManager[IO[str] | IO[bytes]]:
    """Open a unique temporary file beside ``path``; on success it replaces ``path``.

    Parameters
    ----------
    path
        The file to (re)place. Its parent directories are created.
    mode
        ``"w"`` for UTF-8 text, ``"wb"`` for bytes.

    Returns
    -------
    context manager
        Entered, it gives the open temporary file. When the ``with`` block raises, the
        temporary file is removed and ``path`` is left untouched.
    """
    return _atomic_stream(path, mode)


@contextlib.contextmanager
def _atomic_stream(path: str | Path, mode: Literal["w", "wb"]) -> Iterator[IO[str] | IO[bytes]]:
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    descriptor, name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    temporary = Path(name)
    try:
        encoding = "utf-8" if mode == "w" else None
        with os.fdopen(descriptor, mode, encoding=encoding) as stream:
            yield stream
            stream.flush()
            os.fsync(stream.fileno())
        # mkstemp creates the file 0600; give it the mode a plain open() would have.
        os.chmod(temporary, 0o666 & ~_UMASK)
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def exclusive_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive advisory lock on the file ``path`` (created if missing) for a block.

    POSIX ``flock``: it excludes other processes and other threads that lock the same file
    through their own ``exclusive_lock``. Where ``fcntl`` does not exist it locks nothing. A
    symbolic link at ``path`` is refused, never followed (a link planted there would have the
    lock file created, or opened for writing, wherever it points).

    Raises
    ------
    OSError
        ``ELOOP`` when ``path`` is a symbolic link, naming it; or the file cannot be opened.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
    try:
        descriptor = os.open(path, flags, 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP or Path(path).is_symlink():
            raise OSError(
                errno.ELOOP,
                f"the lock file {path} is a symbolic link: pytest-pbs does not follow links "
                "where it writes; remove the link",
            ) from None
        raise
    with os.fdopen(descriptor, "a") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; see :func:`atomic_writer`.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    OSError
        If the directory cannot be created or written; no temporary file is left behind.
    """
    with atomic_writer(path, "w") as stream:
        stream.write(text)
    return Path(path)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; see :func:`atomic_writer`.

    Returns
    -------
    Path
        ``path``.
    """
    with atomic_writer(path, "wb") as stream:
        stream.write(data)
    return Path(path)


def create_text_exclusively(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` only if ``path`` does not exist yet, atomically.

    The content is written completely to a unique temporary file beside ``path`` first, then
    given its name by a hard link, which fails when the name exists: of two writers racing for
    one name exactly one succeeds, and a reader never sees a partial file.

    Raises
    ------
    FileExistsError
        If ``path`` exists (it is left untouched).
    OSError
        If the directory cannot be written; no temporary file is left behind.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    descriptor, name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    temporary = Path(name)
    try:
        with os.fdopen(descriptor, "w", encoding="utf-8") as stream:
            stream.write(text)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o666 & ~_UMASK)
        os.link(temporary, target)
    finally:
        temporary.unlink(missing_ok=True)
    return target


def write_json_document(path: str | Path, data: Mapping[str, object], *, indent: int = 2) -> Path:
    """Write ``data`` as indented JSON (no NaN or infinity) atomically.

    Raises
    ------
    ValueError
        If ``data`` holds a NaN or an infinite float (JSON has neither).
    """
    return atomic_write_text(path, json.dumps(data, indent=indent, allow_nan=False) + "\n")


@functools.cache
def schema(kind: DocumentKind) -> dict[str, Any]:
    """The JSON Schema of one document kind, read from the installed package."""
    name = {
        "rollout-header": "rollout-log",
        "rollout-record": "rollout-log",
    }.get(kind, kind)
    folder = resources.files("pytest_pbs") / "schemas"
    text = (folder / f"{name}.schema.json").read_text(encoding="utf-8")
    loaded: dict[str, Any] = json.loads(text)
    if kind == "rollout-header":
        return {**loaded["$defs"]["header_line"], "$defs": loaded["$defs"]}
    if kind == "rollout-record":
        return {**loaded["$defs"]["record_line"], "$defs": loaded["$defs"]}
    return loaded


class _SchemaError(Protocol):
    """What :func:`validate_document` reads of a ``jsonschema.ValidationError``."""

    message: str
    validator: object  # the schema keyword that failed, e.g. "required"
    absolute_path: Sequence[str | int]


class _Validator(Protocol):
    def iter_errors(self, instance: object) -> Iterator[_SchemaError]: ...


class _GridCell(TypedDict):
    row: int
    col: int


class _CellsOnGrid(TypedDict):
    """A validated report's or manifest's grid and cells (their schemas require both)."""

    grid: int
    cells: list[_GridCell]


class _Region(TypedDict):
    cells: list[list[int]]


class _CountedCell(TypedDict):
    row: int
    col: int
    n: int
    failures: int


class _ReportCells(TypedDict):
    """What :func:`_check_report_cells` reads of a validated report."""

    grid: int
    cells: list[_CountedCell]
    regions: list[_Region]


class _StoredRun(TypedDict):
    tests: dict[str, _ReportCells]


@functools.cache
def _validator(kind: DocumentKind) -> _Validator:
    import jsonschema  # type: ignore[import-untyped]
    import referencing

    # the stored-run schema refers to the report schema by its id
    report = referencing.Resource.from_contents(schema("report"))
    registry = referencing.Registry().with_resource(report.id() or "", report)
    return jsonschema.Draft202012Validator(schema(kind), registry=registry)


def _field(path: Iterable[str | int]) -> str:
    """``cells[3].row`` from a jsonschema error path."""
    text = ""
    for part in path:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text or "(top level)"


#: The newest layout version of each versioned document this pytest-pbs reads and writes.
VERSIONS: dict[str, int] = {"report": 1, "manifest": 1, "factors": 1}


def _check_version(data: object, kind: str, where: str) -> None:
    """Refuse a document written in a newer layout than this pytest-pbs knows."""
    newest = VERSIONS.get(kind)
    version = data.get("version") if isinstance(data, Mapping) else None
    if newest is None or not isinstance(version, int) or isinstance(version, bool):
        return
    if version > newest:
        raise PbsInputError(
            f"{where}: a pytest-pbs {_NOUN[kind]} of layout version {version}, newer than "
            f"this pytest-pbs reads (version {newest} and older): it was written by a later "
            "release; upgrade pytest-pbs (pip install -U pytest-pbs) to read it"
        )


def validate_document(data: object, kind: DocumentKind, where: str) -> None:
    """Check one parsed document against its schema and the grid.

    Parameters
    ----------
    data
        The parsed JSON value.
    kind
        Which schema applies.
    where
        The file (or ``file:line``) the value came from, for the message.

    Raises
    ------
    PbsInputError
        Naming ``where``, the first offending field and what was wrong with it.
    """
    _check_version(data, kind, where)
    if kind == "stored-run" and isinstance(data, Mapping) and isinstance(data.get("tests"), dict):
        for key, report in data["tests"].items():
            _check_version(report, "report", f"{where}: test {key!r}")
    # first: a file name that could leave the folder is refused in words, not by a pattern
    check_named_files(data, kind, where)
    errors = sorted(
        _validator(kind).iter_errors(data),
        key=lambda e: (list(map(str, e.absolute_path)), e.message),
    )
    if errors:
        error = errors[0]
        what = error.message
        same = [e for e in errors if list(e.absolute_path) == list(error.absolute_path)]
        missing = [repr(e.message.split("'")[1]) for e in same if e.validator == "required"]
        if error.validator == "required" and len(missing) > 1:
            what = f"missing required keys {', '.join(missing)}"
        shown = len(missing) if error.validator == "required" else 1
        more = f" (and {len(errors) - shown} more problem(s))" if len(errors) > shown else ""
        raise PbsInputError(
            f"{where}: not a valid pytest-pbs {_NOUN[kind]}: field {_field(error.absolute_path)}: "
            f"{what}{more}"
        )
    prefix = f"{where}: not a valid pytest-pbs {_NOUN[kind]}"
    # the schema passed: the document has the keys and types these checks read
    if kind == "report":
        _check_report_cells(cast(_ReportCells, data), prefix)
    elif kind == "stored-run":
        for key, report in cast(_StoredRun, data)["tests"].items():
            _check_report_cells(report, f"{prefix}: test {key!r}")
    elif kind == "manifest":
        _check_cells_in_grid(cast(_CellsOnGrid, data), prefix)


def _check_cells_in_grid(data: _CellsOnGrid | _ReportCells, where: str) -> None:
    n = int(data["grid"])
    seen: set[tuple[int, int]] = set()
    cells: Sequence[_GridCell] = data["cells"]
    for index, cell in enumerate(cells):
        for axis in ("row", "col"):
            if cell[axis] >= n:
                raise PbsInputError(
                    f"{where}: field cells[{index}].{axis}: {cell[axis]} is outside the "
                    f"{n} x {n} grid (valid 0 .. {n - 1})"
                )
        pair = (cell["row"], cell["col"])
        if pair in seen:
            raise PbsInputError(
                f"{where}: field cells[{index}]: cell r{pair[0]}c{pair[1]} is listed twice"
            )
        seen.add(pair)


def _check_report_cells(report: _ReportCells, where: str) -> None:
    _check_cells_in_grid(report, where)
    n = int(report["grid"])
    for index, cell in enumerate(report["cells"]):
        if cell["failures"] > cell["n"]:
            raise PbsInputError(
                f"{where}: field cells[{index}].failures: {cell['failures']} failures in "
                f"{cell['n']} rollouts"
            )
    for index, region in enumerate(report["regions"]):
        for position, (row, col) in enumerate(region["cells"]):
            if row >= n or col >= n:
                raise PbsInputError(
                    f"{where}: field regions[{index}].cells[{position}]: [{row}, {col}] is "
                    f"outside the {n} x {n} grid"
                )


def _reject_constant(token: str) -> float:
    raise ValueError(f"{token} is not valid JSON")


def read_text(path: str | Path, noun: str) -> str:
    """The UTF-8 text of ``path``; :class:`PbsInputError` naming it if missing or unreadable."""
    file = Path(path)
    try:
        return file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PbsInputError(f"{file}: {noun} not found") from None
    except IsADirectoryError:
        expected = noun if noun.endswith("file") else f"{noun} file"
        raise PbsInputError(f"{file}: is a directory, expected a {expected}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PbsInputError(f"{file}: cannot read the {noun} ({exc})") from None


def load_json(path: str | Path, noun: str) -> object:
    """Parse one JSON file; :class:`PbsInputError` naming it if missing or unreadable."""
    file = Path(path)
    text = read_text(file, noun)
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except ValueError as exc:
        raise PbsInputError(f"{file}: not a readable {noun}: malformed JSON ({exc})") from None


def read_json_document(path: str | Path, kind: DocumentKind) -> dict[str, Any]:
    """Read and validate one pytest-pbs JSON document.

    Parameters
    ----------
    path
        The file.
    kind
        ``"report"`` (``*.report.json``, the output of ``analyze`` and ``simulate``),
        ``"manifest"`` (``*.manifest.json``) or ``"stored-run"`` (a ``.pbs/`` entry).

    Returns
    -------
    dict
        The document as parsed.

    Raises
    ------
    PbsInputError
        If the file is missing, unreadable, not JSON, or breaks its schema; the message names
        the file, the field and what was wrong.
    """
    data = load_json(path, _NOUN[kind])
    validate_document(data, kind, str(path))
    return data  # type: ignore[return-value]
