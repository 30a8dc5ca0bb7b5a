"""``--pbs-resume``'s plugin side: what the journals hold, and their settings checked at
collection (the journal itself is :mod:`pytest_pbs.run.journal`)."""

from __future__ import annotations

from pathlib import Path

from pytest_pbs.options import PbsSettings
from pytest_pbs.run.journal import JournalContext

__all__ = ["check_journal_headers", "resume_note"]


def resume_note(report_dir: Path) -> str:
    """What ``--pbs-resume`` found in the report directory's journals."""
    from pytest_pbs.run.journal import read_journal_file

    files = [read_journal_file(p) for p in sorted(report_dir.glob("*.journal/*.jsonl"))]
    done = sum(not e.record.is_error for f in files for e in f.entries)
    torn = sum(f.torn for f in files)
    return (
        f"pytest-pbs: --pbs-resume found {done} finished rollout(s) in {len(files)} journal "
        f"file(s) under {report_dir}" + (f" ({torn} torn line(s) dropped)" if torn else "")
    )


def check_journal_headers(journal: JournalContext, name: str, settings: PbsSettings) -> None:
    """Refuse at collection to resume journals of test ``name`` written with other settings.

    Raises
    ------
    JournalMismatch
        Naming the journal file and the setting that differs.
    """
    from pytest_pbs.run.journal import check_settings, journal_headers

    for path, header in journal_headers(journal.root, name):
        if header.get("run") != journal.run:
            check_settings(path, header, settings.to_json())
