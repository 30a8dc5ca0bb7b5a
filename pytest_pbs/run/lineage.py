"""Which earlier run a ``--pbs-resume`` continues, and the report folder's links refused.

A resume continues the *latest* run only: the one ``<root>/.pbs-journal-run.json`` names,
``{"run": ID, "continues": [IDS]}``. A fresh run names itself there (``continues`` empty) when
it journals its first rollout (so ``--collect-only`` or a run that fails before any rollout
leaves the folder as it was); a resume names itself at once, as it starts (its workers read
it), continuing the run the folder named before plus every run that one continued. Journal
files of any other run are never reused, whatever they hold: an older run with another
policy, a parametrize variant dropped since, a run whose successor was started fresh and
killed before it journaled anything. A folder without the file (journals of an older
pytest-pbs) is resumed as before, from every earlier run.

pytest-pbs never follows a symbolic link where it writes its own files in the report
folder (the journal folders and files, this file): a link planted there is refused with a
clear error (:func:`refuse_link`), not followed.
"""

from __future__ import annotations

import errno
import json
from dataclasses import dataclass
from pathlib import Path

from pytest_pbs.core.files import atomic_write_text

__all__ = [
    "MARKER",
    "RunLineage",
    "name_latest",
    "read_lineage",
    "refuse_link",
    "start_lineage",
    "worker_lineage",
]

#: The file naming the latest run of a report folder.
MARKER = ".pbs-journal-run.json"


@dataclass(frozen=True)
class RunLineage:
    """This run and the earlier runs whose journals it may reuse.

    Attributes
    ----------
    run : str
        This run's id.
    continues : tuple of str or None
        The earlier runs it continues (empty: a fresh run; None: every earlier run, for a
        folder written by a pytest-pbs without the marker file).
    """

    run: str
    continues: tuple[str, ...] | None

    def reusable(self, run: str | None) -> bool:
        """Whether journal files written by ``run`` may be reused by this run."""
        if run is None or run == self.run:
            return False
        return self.continues is None or run in self.continues


def refuse_link(path: Path, what: str) -> None:
    """Raise when ``path`` is a symbolic link (pytest-pbs writes there and never follows one).

    Raises
    ------
    OSError
        ``ELOOP``, naming the link, where it points and what to do.
    """
    if path.is_symlink():
        try:
            target = str(path.readlink())
        except OSError:
            target = "?"
        raise OSError(
            errno.ELOOP,
            f"{what} {path} is a symbolic link (to {target}): pytest-pbs does not follow links "
            "where it writes in the report directory; remove the link (or choose another "
            "--pbs-report directory)",
        )


def read_lineage(root: Path) -> RunLineage | None:
    """The lineage ``root``'s marker file names (None: no marker, or one that does not parse)."""
    path = root / MARKER
    if path.is_symlink() or not path.is_file():
        return None
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
        run, continues = obj["run"], obj["continues"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(run, str) or not (
        isinstance(continues, list) and all(isinstance(r, str) for r in continues)
    ):
        return None
    return RunLineage(run, tuple(continues))


def start_lineage(root: Path, run: str, resume: bool) -> RunLineage:
    """The lineage of ``run`` (the controller, when it starts); a resume is named the latest
    run of ``root`` at once (:func:`name_latest`), a fresh run when it first journals.

    A resume continues the run the folder named before (and what that one continued); a
    folder without a marker but with journals is resumed from every earlier run.

    Raises
    ------
    OSError
        When the marker cannot be written (the report directory is checked writable first).
    """
    previous = read_lineage(root) if resume else None
    if not resume:
        continues: tuple[str, ...] | None = ()
    elif previous is None:
        continues = None if any(root.glob("*.journal/*.jsonl")) else ()
    else:
        continues = (previous.run, *(previous.continues or ()))
    lineage = RunLineage(run, continues)
    if resume:
        name_latest(root, lineage)
    return lineage


def name_latest(root: Path, lineage: RunLineage) -> None:
    """Write ``root``'s marker naming ``lineage``'s run the latest (nothing for a lineage of
    every earlier run, which no marker can say)."""
    if lineage.continues is not None:  # os.replace: a planted link is replaced, not followed
        document = {"run": lineage.run, "continues": list(lineage.continues)}
        atomic_write_text(root / MARKER, json.dumps(document) + "\n")


def worker_lineage(root: Path, run: str) -> RunLineage:
    """The lineage of an xdist worker of ``run``: the one its controller named in ``root``.

    Without a marker the folder is an older pytest-pbs's (every earlier run); a marker naming
    another run (a second pytest run started in the same folder since) leaves nothing to reuse.
    """
    named = read_lineage(root)
    if named is None:
        return RunLineage(run, None)
    if named.run != run:
        return RunLineage(run, ())
    return named
