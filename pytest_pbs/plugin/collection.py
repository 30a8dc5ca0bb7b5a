"""Collection: a pbs-marked test becomes one item per grid cell, after every check that can be
made before a rollout runs (a refused test is a collection error: exit code 4)."""

from __future__ import annotations

import warnings

import pytest

from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import PbsSettings, resolve_settings
from pytest_pbs.plugin.baselines import check_baselines
from pytest_pbs.plugin.config import ERROR_PREFIX
from pytest_pbs.plugin.items import ARMS, cell_param, cell_params, stem_clash, test_key
from pytest_pbs.plugin.state import PbsState

__all__ = ["LEVELS_FIXTURE", "parametrize_cells", "refuse_shared_stems"]

#: The internal fixture a test with ``factors=`` is parametrised over (its level combinations).
LEVELS_FIXTURE = "_pbs_levels"


def parametrize_cells(metafunc: pytest.Metafunc, marker: pytest.Mark, state: PbsState) -> None:
    """Resolve the test's settings, check them, and parametrize ``pbs_cell`` over its cells.

    Raises
    ------
    pytest.Collector.CollectError
        For a refused test, with the message of what was wrong and how to fix it.
    """
    name = metafunc.definition.nodeid
    try:
        if "pbs_cell" not in metafunc.fixturenames:
            raise PbsInputError(f"{name} is marked pbs but does not use the pbs_cell fixture")
        settings = _resolve(state, marker, name)
        _check_test(state, name, settings)
    except PbsInputError as exc:
        raise pytest.Collector.CollectError(f"{ERROR_PREFIX} {exc}") from None
    if not settings.early_stop and state.config.early_stop_run_wide:
        warnings.warn(
            f"pytest-pbs: {name} runs at its full budget: early stop does not apply to a test "
            "with factor axes or a staged strategy of its own",
            stacklevel=1,
        )
    state.settings[name] = settings
    stages = 0
    if settings.early_stop:
        from pytest_pbs.core.stats.sequential import stage_bounds

        stages = len(stage_bounds(settings.k, settings.early_stop))
    arms = ARMS if state.config.options.control else ARMS[:1]
    cells = cell_params(settings.grid, arms=arms, stages=stages)
    if settings.factors:
        # one item per (level combination, cell); the cell id stays the last part of the id
        from pytest_pbs.core.factors import level_combinations, level_id

        combos = level_combinations(settings.factors)
        ids = [level_id(c) for c in combos]
        metafunc.parametrize(LEVELS_FIXTURE, combos, ids=ids, indirect=True)
    ids = [cell.id for cell in cells]
    metafunc.parametrize("pbs_cell", cells, ids=ids, indirect=True, scope="function")


def _resolve(state: PbsState, marker: pytest.Mark, name: str) -> PbsSettings:
    """The test's settings: marker > command line > ini > default."""
    kwargs: dict[str, object] = dict(marker.kwargs)
    if marker.args:
        if len(marker.args) > 1 or "workspace" in kwargs:
            raise PbsInputError(
                f"@pytest.mark.pbs of {name} takes one positional argument (workspace)"
            )
        kwargs["workspace"] = marker.args[0]
    options = state.config.options
    return resolve_settings(
        kwargs,
        options.test_command_line,
        options.test_ini,
        name,
        session_random_seed=state.config.random_seed,
    )


def _check_test(state: PbsState, name: str, settings: PbsSettings) -> None:
    """Refuse what this test cannot run with (each message says why and what to drop)."""
    config = state.config
    if config.gated:
        check_baselines(state, name, settings)
    if settings.strategy != "uniform" and config.report_dir is None:
        from pytest_pbs.core.search import get_strategy

        if get_strategy(settings.strategy).n_stages > 1:
            raise PbsInputError(
                f"strategy {settings.strategy!r} of {name} runs in stages, one per pytest "
                "run; give --pbs-report=DIR so the stages' rollouts are kept between runs"
            )
    if state.journal is not None and state.journal.resume:
        from pytest_pbs.plugin.resume import check_journal_headers

        check_journal_headers(state.journal, name, settings)
    if settings.early_stop:
        _check_early_stop(state, name)
        if settings.factors:
            raise PbsInputError(
                f"early stop of {name} cannot be combined with factors= (each level "
                "combination is a test of its own, compared at the end): drop one of them"
            )


def _check_early_stop(state: PbsState, name: str) -> None:
    """Refuse what ``--pbs-early-stop`` cannot run with."""
    config = state.config
    clash = None
    if config.options.control:
        clash = "--pbs-control (the control arm is not staged)"
    elif config.executor.name != "process":
        clash = "--pbs-executor=ray (its first item submits every cell of the test at once)"
    elif config.options.resume:
        clash = "--pbs-resume (stages are decided within one run)"
    if clash is not None:
        raise PbsInputError(
            f"early stop of {name} cannot be combined with {clash}: drop one of them"
        )


def refuse_shared_stems(report: pytest.CollectReport, state: PbsState) -> None:
    """Fail the collection of a module whose pbs test would share its report stem with
    another test's (``"x y"`` and ``"x_y"``; ``a/test_m.py`` and ``b/test_m.py``): the two
    would share one journal, one stage plan and one set of report files."""
    from pytest_pbs.core.files import report_stem

    items = [i for i in report.result if isinstance(i, pytest.Item) and cell_param(i)]
    message = stem_clash(dict.fromkeys(test_key(i) for i in items), state.stems, report_stem)
    if message is not None:
        report.outcome = "failed"
        report.longrepr = f"{ERROR_PREFIX} {message}"
        report.result = []
