"""Files a document names, confined to the document's own folder.

A report JSON names the top view stored beside it (``top_view.file``), a factors JSON the
report, manifest and HTML page of each level combination (``combinations[i].report`` ...). Such
a document may come from a shared folder or another machine, so a name in it is only ever read
as a file *inside the document's folder*: an absolute path, a ``..`` step, a drive or URL
(``C:``, ``file:``, ``javascript:``) or a symlink whose target lies outside the folder is
refused with :class:`~pytest_pbs.errors.PbsInputError` naming the document, the field and the
name. Otherwise ``pytest-pbs report --html`` would embed any image on disk into the page it
writes, and a factors page would link anywhere.

:func:`check_named_files` is the check on the text alone (run whenever a document is read);
:func:`confined_file` adds the one on disk (symlinks), right before the file is read.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Iterator, Mapping
from pathlib import Path, PureWindowsPath

from pytest_pbs.errors import PbsInputError

__all__ = [
    "check_named_files",
    "confined_file",
    "named_file_problem",
    "named_files",
    "read_confined_bytes",
]

#: Fields of a level combination in a factors JSON that name a file beside it.
_COMBINATION_FILES = ("report", "manifest", "html")


def named_file_problem(name: object) -> str | None:
    """Why ``name`` cannot name a file inside a document's folder, or None when it can.

    Judged on the text alone: a relative path of plain steps (``a.png``, ``sub/a.png``).
    """
    if not isinstance(name, str) or not name:
        return "is not a file name"
    if "\x00" in name:
        return "holds a NUL character"
    if ":" in name:
        return "names a drive or a URL, not a file in the folder"
    if name.startswith(("/", "\\")) or PureWindowsPath(name).is_absolute():
        return "is an absolute path"
    if ".." in re.split(r"[/\\]", name):
        return "climbs out of the folder with '..'"
    return None


def named_files(data: object, kind: str) -> Iterator[tuple[str, object]]:
    """``(field, name)`` of every file a parsed document of ``kind`` names.

    Tolerant of any shape (the schema check comes after): what is not where a name belongs is
    not yielded.
    """
    if not isinstance(data, Mapping):
        return
    if kind == "report":
        view = data.get("top_view")
        if isinstance(view, Mapping) and "file" in view:
            yield "top_view.file", view["file"]
    elif kind == "stored-run":
        tests = data.get("tests")
        for key, report in tests.items() if isinstance(tests, Mapping) else ():
            for field, name in named_files(report, "report"):
                yield f"tests[{key!r}].{field}", name
    elif kind == "factors":
        combinations = data.get("combinations")
        for index, entry in enumerate(combinations if isinstance(combinations, list) else ()):
            for field in _COMBINATION_FILES:
                if isinstance(entry, Mapping) and field in entry:
                    yield f"combinations[{index}].{field}", entry[field]


def _refusal(where: str, field: str, name: object, problem: str) -> PbsInputError:
    return PbsInputError(
        f"{where}: {field}: {name!r} {problem}; a pytest-pbs document names only files "
        "in its own folder: keep the file beside it and give its file name (as pytest-pbs "
        "writes it), or remove the field"
    )


def check_named_files(data: object, kind: str, where: str) -> None:
    """Refuse a document one of whose file names could leave its folder (text alone).

    Raises
    ------
    PbsInputError
        Naming ``where``, the field and the name.
    """
    for field, name in named_files(data, kind):
        problem = named_file_problem(name)
        if problem is not None:
            raise _refusal(where, f"field {field}", name, problem)


def confined_file(
    folder: str | Path, name: object, *, where: str, field: str, noun: str = "field"
) -> Path:
    """The real path of file ``name`` inside ``folder``, links resolved.

    Parameters
    ----------
    folder
        The folder of the document that names the file.
    name
        The name as the document gives it.
    where, field
        The document and the field, for the message.
    noun
        What ``field`` is (the message reads ``<where>: <noun> <field>: ...``).

    Returns
    -------
    Path
        The resolved path (it may not exist); it lies inside ``folder``'s resolved path.

    Raises
    ------
    PbsInputError
        If the name is not a plain relative name, or it (or a folder on its way) is a link
        whose target lies outside ``folder``.
    """
    what = f"{noun} {field}"
    problem = named_file_problem(name)
    if problem is not None:
        raise _refusal(where, what, name, problem)
    base = Path(folder).resolve()
    target = (Path(folder) / str(name)).resolve()
    if not target.is_relative_to(base):
        raise _refusal(where, what, name, f"is a link that leads out of the folder (to {target})")
    return target


def read_confined_bytes(
    folder: str | Path, name: object, *, where: str, field: str
) -> bytes | None:
    """The bytes of :func:`confined_file` (None when there is no such regular file).

    The resolved path is opened without following a link, so a link put in its place after the
    check is not followed either.
    """
    path = confined_file(folder, name, where=where, field=field)
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0)
    try:
        descriptor = os.open(path, flags)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise PbsInputError(f"{where}: field {field}: cannot read {path} ({exc})") from None
    with os.fdopen(descriptor, "rb") as stream:
        if not stat.S_ISREG(os.fstat(stream.fileno()).st_mode):
            return None
        return stream.read()
