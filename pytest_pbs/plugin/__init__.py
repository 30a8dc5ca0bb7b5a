"""The pytest plugin (entry point ``pytest11: pbs = pytest_pbs.plugin``): the hooks, each a few
lines that hand the work to the module named after it.

=================  ========================================================================
``config``         :class:`PbsConfig`: every option read once, sent to the xdist workers
``state``          :class:`PbsState`: what one process holds, on one stash key
``items``          the cell items and the one grammar of their ids (``r2c3``, ...)
``collection``     a pbs test -> one item per cell, after every check before a rollout
``fixture``        the ``pbs_cell`` fixture and the payload its item sends
``controller``     the process that sees every report: payloads, early stop, session end
``crash``          a crashed worker's cell: journaled rollouts back, the rest errors
``xdist``          the hooks and helpers that exist only with pytest-xdist
``executor``       the ``--pbs-executor=ray`` start while pytest collects
``baselines``      ``--pbs-baseline`` / ``--pbs-compare`` read and checked
``resume``         ``--pbs-resume``'s checks and note
``output``         the terminal summary and the JUnit XML properties
=================  ========================================================================

Only this package imports pytest; the statistics run in :mod:`pytest_pbs.core` through
:class:`pytest_pbs.results.session.PbsSession`.
"""

from __future__ import annotations

from collections.abc import Generator

import pytest

from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import MARKER_HELP, register_options
from pytest_pbs.plugin.config import ERROR_PREFIX, PbsConfig
from pytest_pbs.plugin.fixture import pbs_cell, pbs_levels
from pytest_pbs.plugin.state import STATE, PbsState, open_state, state_of

__all__ = ["PbsConfig", "PbsState", "pbs_cell", "pbs_levels"]


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("pbs", "positional blind spots (pytest-pbs)")
    # pytest >= 9.2 lets a TOML config give numbers for typed ini keys (pbs_grid = 3)
    typed_ini = tuple(int(p) for p in pytest.__version__.split(".")[:2]) >= (9, 2)
    register_options(group.addoption, parser.addini, typed_ini=typed_ini)


def pytest_configure(config: pytest.Config) -> None:
    from pytest_pbs.plugin.controller import Controller
    from pytest_pbs.plugin.executor import start_executor

    config.addinivalue_line("markers", MARKER_HELP)
    try:
        state = config.stash[STATE] = open_state(config)
    except PbsInputError as exc:
        raise pytest.UsageError(f"{ERROR_PREFIX} {exc}") from None
    if not state.is_worker:
        config.pluginmanager.register(Controller(config, state), "pbs-controller")
        state.executor_start = start_executor(config, state.config.executor)
    if config.pluginmanager.hasplugin("xdist"):
        from pytest_pbs.plugin.xdist import XdistHooks

        config.pluginmanager.register(XdistHooks(), "pbs-xdist")


def pytest_report_header(config: pytest.Config) -> str:
    seed = state_of(config).config.run_seed
    return f"pbs: seed {seed} (reproduce with --pbs-seed={seed})"


# trylast: after @pytest.mark.parametrize, so the cell id is the last part of every item id
@pytest.hookimpl(trylast=True)
def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    marker = metafunc.definition.get_closest_marker("pbs")
    if marker is not None:
        from pytest_pbs.plugin.collection import parametrize_cells

        parametrize_cells(metafunc, marker, state_of(metafunc.config))


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(
    collector: pytest.Collector,
) -> Generator[None, pytest.CollectReport, pytest.CollectReport]:
    from pytest_pbs.plugin.collection import refuse_shared_stems

    report = yield
    refuse_shared_stems(report, state_of(collector.config))
    return report


# the outermost wrapper: whatever reordered the items (pytest-randomly, say) did so before
@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> Generator[None, object, object]:
    from pytest_pbs.plugin.items import order_stages

    result = yield
    order_stages(items)
    return result


@pytest.hookimpl(tryfirst=True)
def pytest_runtestloop(session: pytest.Session) -> None:
    """Wait for the executor of ``--pbs-executor`` before the first item."""
    state = state_of(session.config)
    if state.executor_start is not None:
        state.executor = state.executor_start.result()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    from pytest_pbs.plugin.fixture import attach_payload, mark_usage_error

    report = yield
    if report.when == "call":
        mark_usage_error(call, report)
        attach_payload(item, report)
    elif report.when == "teardown":  # a cell whose call never ran sends nothing
        state_of(item.config).cells.pop(item.nodeid, None)
    return report


# tryfirst wrapper: outside the terminal reporter's, so that the gate's verdict comes after
# pytest's own "49 passed" line, as the last line of the run
@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_sessionfinish(session: pytest.Session) -> Generator[None, object, object]:
    result = yield
    controller = session.config.pluginmanager.get_plugin("pbs-controller")
    if controller is not None:
        controller.write_gate_line()
    return result


def pytest_unconfigure(config: pytest.Config) -> None:
    state = config.stash.get(STATE, None)
    if state is not None:
        state.close()
