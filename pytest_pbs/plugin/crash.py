"""Crash forensics: when xdist loses a worker in the middle of a cell item, that cell's
finished rollouts come back from the rollout journal and its unfinished ones become "worker
crashed" error outcomes."""

from __future__ import annotations

from pathlib import Path
from typing import cast

from pytest_pbs.core.payload import CellPayload
from pytest_pbs.plugin.items import CellItem
from pytest_pbs.plugin.xdist import exit_reason
from pytest_pbs.results.session import PbsSession
from pytest_pbs.run.journal import JournalContext

__all__ = ["crashed_cell"]


def crashed_cell(
    journal: JournalContext | None,
    session: PbsSession,
    item: CellItem,
    nodeid: str,
    report: object,
) -> tuple[CellPayload | None, str | None]:
    """The payload of the crashed cell item (or None) and a warning to print.

    Parameters
    ----------
    journal
        The controller's journal context (None: the run journals nothing).
    session
        The payloads gathered so far (the test's settings and labels when the dead worker's
        journal has no header yet).
    item
        The crashed item, read from its node id.
    nodeid
        Its node id, for the warning.
    report
        The report xdist made for the crash (its ``node`` is the dead worker).
    """
    from pytest_pbs.run.journal import crash_payload, journal_dir, read_journal

    if journal is None:
        return None, None
    key, param = item.key, item.param
    node = getattr(report, "node", None)
    reason = exit_reason(node)
    others = session.payloads.get(key) or session.control_payloads.get(key) or {}
    known = next(iter(others.values()), None)
    payload = crash_payload(
        read_journal(journal_dir(Path(journal.root), key)),
        key=key,
        row=param.row,
        col=param.col,
        arm=param.arm,
        run=journal.run,
        worker=str(getattr(getattr(node, "gateway", None), "id", "")),
        reason=f"{reason} while running this cell",
        settings=None if known is None else known["settings"],
        labels=None if known is None else known["labels"],
    )
    if payload is None:
        return None, (
            f"pytest-pbs: {reason} in {nodeid} before it journaled anything; that cell is "
            "reported missing"
        )
    warning = f"pytest-pbs: {reason} in {nodeid}; its unfinished rollouts are errors"
    return cast(CellPayload, payload), warning
