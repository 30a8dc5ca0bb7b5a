"""The ``pbs_cell`` fixture: one :class:`~pytest_pbs.run.cell.PbsCell` per cell item, and what
it sends to the controller when the item's call ends."""

from __future__ import annotations

import functools
import re

import pytest

from pytest_pbs.core.factors import Level
from pytest_pbs.errors import PbsUsageError
from pytest_pbs.plugin.collection import LEVELS_FIXTURE
from pytest_pbs.plugin.config import ERROR_PREFIX
from pytest_pbs.plugin.items import (
    CellParam,
    cell_param,
    definition_of,
    early_stop_cells,
    test_key,
)
from pytest_pbs.plugin.state import PbsState, state_of
from pytest_pbs.run.cell import PbsCell
from pytest_pbs.run.executors import CellWork
from pytest_pbs.run.journal import JournalError, JournalMismatch

__all__ = ["attach_payload", "mark_usage_error", "pbs_cell", "pbs_levels"]


@pytest.fixture(name=LEVELS_FIXTURE)
def pbs_levels(request: pytest.FixtureRequest) -> dict[str, Level]:
    """The item's factor levels (``{}`` for a test without ``factors=``)."""
    return dict(getattr(request, "param", {}))


@pytest.fixture
def pbs_cell(request: pytest.FixtureRequest, _pbs_levels: dict[str, Level]) -> PbsCell:
    """The grid cell this item of a pbs-marked test covers (see :class:`pytest_pbs.PbsCell`)."""
    item = request.node
    param = getattr(request, "param", None)
    if not isinstance(param, CellParam):
        raise pytest.UsageError(
            f"{ERROR_PREFIX} the pbs_cell fixture of {item.nodeid} needs @pytest.mark.pbs(...)"
        )
    state = state_of(request.config)
    if param.stage > 1:
        _skip_if_settled(state, request.session, test_key(item), param.stage)
    cell = make_cell(state, item, param)
    if state.journal is not None:
        journal = state.journal.cell(cell.test_key, cell.settings.to_json(), cell.arm, cell.stage)
        cell.attach_journal(journal)
    cell.cache = state.factories
    if state.executor is not None:
        cell.executor = state.executor
        cell.plan = functools.partial(_plan_test, state, request.session)
    state.cells[item.nodeid] = cell
    return cell


def _skip_if_settled(state: PbsState, session: pytest.Session, key: str, stage: int) -> None:
    """Skip an early-stop item whose test's verdict an earlier stage settled.

    Under xdist the item first waits (at most ``WAIT_SECONDS``) for the previous stage's
    decision, so that what runs does not depend on ``-n``; in one process that decision is
    already made when the item starts. No item waits for a stage this run did not collect
    any item of (deselected): that decision never comes.
    """
    from pathlib import Path

    from pytest_pbs.results.early_stop import WAIT_SECONDS, DecisionBoard

    if state.early_items is None:
        state.early_items = early_stop_cells(i.nodeid for i in session.items)
    collected = stage - 1 in state.early_items.get(key, {})
    wait = WAIT_SECONDS if state.is_worker and collected else 0.0
    stopped = DecisionBoard(Path(state.config.early_dir)).wait(key, stage, wait)
    if stopped is not None:
        pytest.skip(f"not needed: the early-stop verdict was settled at stage {stopped}")


def make_cell(state: PbsState, item: pytest.Item, param: CellParam) -> PbsCell:
    """The :class:`PbsCell` of a cell item (its positions drawn lazily)."""
    settings = state.settings[definition_of(item)]
    key = test_key(item)
    row, col, arm = param.row, param.col, param.arm
    if param.stage:
        from pytest_pbs.core.stats.sequential import stage_bounds

        k_range = stage_bounds(settings.k, settings.early_stop)[param.stage - 1]
        return PbsCell(row, col, settings, key, arm, early_stage=param.stage, k_range=k_range)
    if settings.strategy == "uniform":
        callspec = getattr(item, "callspec", None)
        levels = callspec.params.get(LEVELS_FIXTURE, {}) if callspec is not None else {}
        return PbsCell(row, col, settings, key, arm, factors=levels)
    if key not in state.plans:
        from pytest_pbs.results.emit import report_stem
        from pytest_pbs.results.stages import plan_stage

        state.plans[key] = plan_stage(settings, report_stem(key), state.config.report_dir)
    plan = state.plans[key]
    return PbsCell(
        row,
        col,
        settings,
        key,
        arm,
        stage=plan.stage,
        positions=plan.positions.get((row, col), []),
        feasible_cell=bool(plan.feasible[row, col]),
    )


def _plan_test(state: PbsState, session: pytest.Session, key: str) -> list[CellWork]:
    """The :class:`~pytest_pbs.run.executors.CellWork` of every cell item of test ``key`` in this
    session, in run order (what an executor submits when the test's first item runs)."""
    works = []
    for item in session.items:
        param = cell_param(item)
        if param is not None and test_key(item) == key:
            works.append(make_cell(state, item, param).work())
    return works


def attach_payload(item: pytest.Item, report: pytest.TestReport) -> None:
    """Put the cell's payload on its call report (a plain attribute survives xdist's report
    serialisation) and its counts in the item's JUnit properties."""
    state = state_of(item.config)
    cell = state.cells.pop(item.nodeid, None)
    if cell is None:
        return
    payload = cell.payload(
        with_top_view=cell.test_key not in state.top_views_sent,
        n_demos=state.config.options.demos,
    )
    cell.close()
    if payload["top_view"] is not None:
        state.top_views_sent.add(cell.test_key)
    report.pbs_cell = payload  # type: ignore[attr-defined]
    valid = [r for r in payload["records"] if r.get("error") is None]
    # JUnit XML reads the item's user_properties from its teardown report.
    item.user_properties.extend(
        [
            ("pbs_n", len(valid)),
            ("pbs_failures", sum(bool(r["failed"]) for r in valid)),
            ("pbs_errors", len(payload["records"]) - len(valid)),
        ]
    )


def mark_usage_error(call: pytest.CallInfo[None], report: pytest.TestReport) -> None:
    """Mark a call report whose failure is a usage error of the session (exit code 4).

    A :class:`~pytest_pbs.errors.PbsUsageError` repeats in every cell of the test: the
    controller prints it once (by its message without the cell) and the item's own failure
    shrinks to one line pointing there. A journal that cannot be resumed or written is a
    usage error too, its traceback kept.
    """
    excinfo = call.excinfo
    if excinfo is None or not excinfo.errisinstance((PbsUsageError, JournalMismatch, JournalError)):
        return
    message = f"{ERROR_PREFIX} {excinfo.value}"
    report.pbs_usage_error = message  # type: ignore[attr-defined]
    if excinfo.errisinstance(PbsUsageError):
        key = _CELL_IN_MESSAGE.sub("", message)
        report.pbs_usage_key = key  # type: ignore[attr-defined]
        report.longrepr = f"{ERROR_PREFIX} usage error, said once under 'positional blind spots'"


#: The cell a message names (``test_x[r0c3]: ...``), left out where a message is said once.
_CELL_IN_MESSAGE = re.compile(r"\[r[0-9]+c[0-9]+\]")
