"""The ``.pbs/`` store of earlier runs, keyed by machine and commit (like pytest-benchmark's).

Layout: ``.pbs/<machine>/<NNNN>_<commit>[_<name>].json``, each file one session with every
pbs test's report: ``{"id", "name", "machine", "commit", "datetime", "tests": {key: report}}``
(``schemas/stored-run.schema.json``).

Saving is safe under concurrency: the entry is written completely to a unique temporary file,
then given its number by exclusive creation (a hard link that fails when the name exists),
under an advisory lock on the machine folder, so concurrent saves get distinct numbers and
none overwrites another. Listing skips an unreadable or invalid entry with a warning naming
the file, so one corrupt entry does not hide the others.
"""

from __future__ import annotations

import datetime as dt
import json
import platform
import re
import subprocess
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from pytest_pbs.core import defaults
from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.files import create_text_exclusively, exclusive_lock, read_json_document
from pytest_pbs.errors import PbsInputError

DEFAULT_STORE = Path(defaults.DEFAULT_STORE)
_ENTRY = "[0-9][0-9][0-9][0-9]_*.json"


class PbsStoreWarning(UserWarning):
    """A stored run was skipped because its file is unreadable or not a valid stored run."""


def _warn(message: str) -> None:
    warnings.warn(message, PbsStoreWarning, stacklevel=3)


def machine_id() -> str:
    """``<system>-<machine>-<implementation><major.minor>``, e.g. ``Linux-x86_64-CPython3.11``."""
    impl = platform.python_implementation()
    major, minor, _ = platform.python_version_tuple()
    return f"{platform.system()}-{platform.machine()}-{impl}{major}.{minor}"


def current_commit(cwd: Path | None = None) -> str:
    """Short commit of ``cwd`` (``-dirty`` if tracked files changed; ``nocommit`` outside git)."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short=10", "HEAD"],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "nocommit"
    return f"{commit}-dirty" if dirty else commit


@dataclass(frozen=True)
class StoredRun:
    """One saved session.

    Attributes
    ----------
    path : Path
        Its file.
    number : int
        Sequence number within its machine folder (``0001`` ...).
    data : dict
        The file's content.
    """

    path: Path
    number: int
    data: dict[str, object]

    @property
    def id(self) -> str:
        """``<machine>/<file stem>``, usable with ``--pbs-compare=ID``."""
        return f"{self.path.parent.name}/{self.path.stem}"

    @property
    def tests(self) -> dict[str, ReportJson]:
        """Reports by test key."""
        tests = self.data.get("tests", {})  # an object: the stored-run schema says so
        return dict(tests) if isinstance(tests, dict) else {}


class RunStore:
    """Save and look up runs under a store directory (default ``.pbs/``).

    Parameters
    ----------
    root
        The store directory.
    warn
        Called with a message for every entry skipped as unreadable; default
        :func:`warnings.warn` with :class:`PbsStoreWarning`.
    """

    def __init__(self, root: Path = DEFAULT_STORE, warn: Callable[[str], None] = _warn) -> None:
        self.root = Path(root)
        self.warn = warn

    def runs(self, machine: str | None = None) -> list[StoredRun]:
        """Stored runs, oldest first (of one machine, or of all when ``machine`` is None).

        An entry that cannot be read or is not a valid stored run is skipped, and
        :attr:`warn` is called with a message naming its file.
        """
        folders = (
            [self.root / machine]
            if machine
            else sorted(p for p in self.root.glob("*") if p.is_dir())
        )
        found: list[StoredRun] = []
        for folder in folders:
            for path in sorted(folder.glob(_ENTRY)):
                try:
                    found.append(self._load(path))
                except PbsInputError as exc:
                    self.warn(f"skipped a stored run: {exc}")
        found.sort(key=lambda run: (str(run.data.get("datetime", "")), run.number))
        return found

    def _load(self, path: Path) -> StoredRun:
        data = read_json_document(path, "stored-run")
        number = int(path.name[:4]) if path.name[:4].isdigit() else 0
        return StoredRun(path, number, data)

    def save(self, tests: Mapping[str, ReportJson], name: str | None = None) -> StoredRun:
        """Save one session's reports as the next run of this machine.

        Concurrent saves (threads or processes) each get their own number; none overwrites
        another.

        Raises
        ------
        OSError
            If the store cannot be written.
        """
        machine = machine_id()
        folder = self.root / machine
        folder.mkdir(parents=True, exist_ok=True)
        commit = current_commit()
        suffix = f"_{re.sub(r'[^A-Za-z0-9_.-]+', '_', name)}" if name else ""
        with exclusive_lock(folder / ".lock"):  # the numbering is not raced
            number = max((int(p.name[:4]) for p in folder.glob(_ENTRY)), default=0) + 1
            while True:
                path = folder / f"{number:04d}_{commit}{suffix}.json"
                data: dict[str, object] = {
                    "id": f"{machine}/{path.stem}",
                    "name": name,
                    "machine": machine,
                    "commit": commit,
                    "datetime": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                    "tests": tests,
                }
                text = json.dumps(data, indent=1, allow_nan=False) + "\n"
                try:
                    create_text_exclusively(path, text)
                except FileExistsError:  # taken by a writer outside the lock: the next number
                    number += 1
                    continue
                break
        return StoredRun(path, number, data)

    def find(self, spec: str | None, *, machine: str | None = None) -> StoredRun:
        """The run named by ``spec``, among this machine's runs unless ``spec`` names another's.

        ``spec``: None/"" = the latest, a number (``3``, ``0003``), a file stem prefix, a
        ``--pbs-save`` name, or a path to a stored run file; these look only at the runs of
        ``machine`` (default :func:`machine_id`: a shared store holds other machines' runs,
        whose numbers mean something else). A ``<machine>/<stem>`` id names its machine.
        """
        if spec and Path(spec).is_file():
            return self._load(Path(spec))
        here = machine or machine_id()
        if spec and "/" in spec:  # <machine>/<stem>: that machine's folder
            folder = spec.split("/", 1)[0]
            named = [run for run in self.runs(folder) if run.id.startswith(spec)]
            if named:
                return named[-1]
        runs = self.runs(here)
        if not runs:
            raise PbsInputError(self._nothing_here(spec, here))
        if not spec:
            return runs[-1]
        matches = [
            run
            for run in runs
            if run.id == spec
            or run.path.stem.startswith(spec)
            or run.data.get("name") == spec
            or (spec.isdigit() and run.number == int(spec))
        ]
        if not matches:
            known = ", ".join(run.id for run in runs[-5:])
            if spec.endswith((".json", ".jsonl")):
                raise PbsInputError(
                    f"{spec}: file not found, and no stored run under {self.root}/ matches it "
                    f"(latest: {known})"
                )
            raise PbsInputError(
                f"no stored run matches {spec!r} under {self.root}/ (latest: {known})"
            )
        return matches[-1]

    def _nothing_here(self, spec: str | None, machine: str) -> str:
        """Why nothing of ``machine`` can be found, and what to do."""
        others = [run.id for run in self.runs() if run.path.parent.name != machine]
        start = f"{spec}: file not found, and no" if spec else "no"
        if others:
            return (
                f"{start} stored runs of this machine ({machine}) under {self.root}/; it holds "
                f"other machines' runs ({', '.join(others[-3:])}), not compared with by "
                "default: save one here first (--pbs-save), or name one as <machine>/<stem>"
            )
        if spec:
            return (
                f"{start} stored runs under {self.root}/ to look it up in (save one with "
                "--pbs-save or --pbs-autosave)"
            )
        return (
            f"no stored runs under {self.root}/: save one first with --pbs-save or --pbs-autosave"
        )
