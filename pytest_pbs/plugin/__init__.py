"""The pytest plugin: options -> settings, pbs tests -> one item per cell, records -> session.

Only translation between pytest and the core lives here; the statistics run in
:mod:`pytest_pbs.core` through :class:`pytest_pbs.results.session.PbsSession`.
"""

from __future__ import annotations

import functools
import os
import re
import secrets
import shlex
import threading
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from pytest_pbs.core.defaults import DEFAULT_DEMOS
from pytest_pbs.core.lifetime import skip_collections_at_exit
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import (
    MARKER_HELP,
    OPTIONS,
    PbsSettings,
    parse_positive_int,
    register_options,
    resolve_settings,
)
from pytest_pbs.report.progress import Progress
from pytest_pbs.results.session import PbsSession, release_xdist_workers, warm_up_session_end
from pytest_pbs.run.cell import PbsCell
from pytest_pbs.run.journal import JournalContext, JournalError, JournalMismatch

SESSION_KEY = pytest.StashKey[PbsSession]()
SESSION_VALUES_KEY = pytest.StashKey[Mapping[str, Any]]()
SETTINGS_KEY = pytest.StashKey[dict[str, PbsSettings]]()
CELL_KEY = pytest.StashKey[PbsCell]()
PLANS_KEY = pytest.StashKey[dict[str, Any]]()
BASELINES_KEY = pytest.StashKey[dict[str, Any]]()
#: Test keys whose scene top view this process has already sent to the controller.
TOP_VIEWS_SENT_KEY = pytest.StashKey[set[str]]()
#: This process's rollout journal (None: not journaling).
JOURNAL_KEY = pytest.StashKey[JournalContext | None]()
#: A session temporary journal folder the controller made (removed at the end).
JOURNAL_TEMP_KEY = pytest.StashKey[Path | None]()
#: This process's scenes and policies for ``pbs_cell.run``, built once from their factories.
FACTORY_CACHE_KEY = pytest.StashKey[Any]()
#: The session's executor options, and the executor itself once started (``--pbs-executor``).
EXECUTOR_SETTINGS_KEY = pytest.StashKey[Any]()
EXECUTOR_KEY = pytest.StashKey[Any]()
EXECUTOR_START_KEY = pytest.StashKey[Any]()
#: The folder of ``--pbs-early-stop``'s decision board (the controller makes and removes it).
EARLY_DIR_KEY = pytest.StashKey[Path | None]()

# The plugin parametrizes last (trylast), so its cell id is the last part of an item's id.
_CELL_ITEM = re.compile(r"[\[-]r\d+c\d+(?:_control)?\]$")
#: The part of an early-stop item's id before its cell: ``s2-r0c3`` is stage 2.
_EARLY_STAGE = "s"
_ERROR_PREFIX = "pytest-pbs:"


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("pbs", "positional blind spots (pytest-pbs)")
    # pytest >= 9.2 lets a TOML config give numbers for typed ini keys (pbs_grid = 3)
    typed_ini = tuple(int(p) for p in pytest.__version__.split(".")[:2]) >= (9, 2)
    register_options(group.addoption, parser.addini, typed_ini=typed_ini)


def _is_worker(config: pytest.Config) -> bool:
    return hasattr(config, "workerinput")


def _option_values(config: pytest.Config) -> tuple[dict[str, Any], bool]:
    """Command-line / ini values of the per-test options, and whether the seed was 'random'."""
    values: dict[str, Any] = {}
    seed_was_random = False
    for spec in OPTIONS:
        raw = config.getoption(f"pbs_{spec.name}")
        where = f"command-line option {spec.flag}"
        if raw == "":
            raise PbsInputError(f"empty value from {where}: give a value or leave the option out")
        if raw is None:
            raw, where = config.getini(spec.ini), f"ini option {spec.ini}"
        if spec.name == "seed" and isinstance(raw, str) and raw.strip().lower() == "random":
            seed_was_random = True
        values[spec.name] = None if raw in (None, "") else spec.parse(raw, where, spec.name)
    return values, seed_was_random


def _check_writable_dir(path: Path, where: str) -> None:
    """Refuse, before any rollout runs, an output folder that cannot be created or written.

    A file is created and removed there: ``os.access`` calls a read-only folder writable for
    root, a real write does not.
    """
    if path.exists() and not path.is_dir():
        raise PbsInputError(f"{where} {str(path)!r} is a file, not a directory")
    import tempfile

    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".pbs-write-check-"):
            pass
    except OSError as exc:
        raise PbsInputError(
            f"{where} {str(path)!r} is not writable ({type(exc).__name__}: "
            f"{exc.strerror or exc}); give a directory you can write to"
        ) from None


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", MARKER_HELP)
    try:
        values, seed_was_random = _option_values(config)
        demos = config.getoption("pbs_demos")
        n_demos = DEFAULT_DEMOS
        if demos is not None:
            n_demos = parse_positive_int(demos, "command-line option --pbs-demos", "demos")
        if not _is_worker(config):
            report_dir = _report_dir(config)
            if report_dir is not None:
                _check_writable_dir(report_dir, "report directory --pbs-report")
            if config.getoption("pbs_save") is not None or config.getoption("pbs_autosave"):
                _check_writable_dir(Path(config.getoption("pbs_store")), "run store --pbs-store")
    except PbsInputError as exc:
        raise pytest.UsageError(f"{_ERROR_PREFIX} {exc}") from None
    if _is_worker(config):
        workerinput = config.workerinput  # type: ignore[attr-defined]
        values["seed"] = workerinput["pbs_seed"]
        n_demos = int(workerinput.get("pbs_demos", n_demos))
        random_seed = int(workerinput["pbs_random_seed"])
        seed_was_random = bool(workerinput.get("pbs_seed_was_random", seed_was_random))
    else:
        if values["seed"] is None:
            values["seed"] = next(s.default for s in OPTIONS if s.name == "seed")
        # the one draw behind every seed="random" of this session (markers included)
        random_seed = int(values["seed"]) if seed_was_random else secrets.randbits(32)
    config.stash[SESSION_VALUES_KEY] = values
    config.stash[SETTINGS_KEY] = {}
    config.stash[SESSION_KEY] = PbsSession(
        run_seed=int(values["seed"]),
        n_demos=n_demos,
        random_seed=random_seed,
        seed_was_random=seed_was_random,
    )
    config.stash[TOP_VIEWS_SENT_KEY] = set()
    skip_collections_at_exit()
    try:
        _configure_reliability(config)
        config.stash[EXECUTOR_SETTINGS_KEY] = _executor_settings(config)
    except PbsInputError as exc:
        raise pytest.UsageError(f"{_ERROR_PREFIX} {exc}") from None
    if _is_worker(config):
        shipped_dir = config.workerinput.get("pbs_early_dir")  # type: ignore[attr-defined]
        config.stash[EARLY_DIR_KEY] = None if shipped_dir is None else Path(shipped_dir)
    else:
        import tempfile
        import uuid

        # Only named here: the first early-stop decision creates it, so a run without early
        # stop writes nothing there; removed at unconfigure.
        early_dir = Path(tempfile.gettempdir()) / f"pytest-pbs-early-{uuid.uuid4().hex}"
        config.stash[EARLY_DIR_KEY] = early_dir
    if not _is_worker(config):
        config.pluginmanager.register(_Controller(config), "pbs-controller")
        _start_executor(config)
    if config.pluginmanager.hasplugin("xdist"):
        config.pluginmanager.register(_XdistHooks(), "pbs-xdist")


class _XdistHooks:
    """Hooks that exist only with pytest-xdist: the run seed travels to every worker."""

    @pytest.hookimpl
    def pytest_configure_node(self, node: Any) -> None:
        session = node.config.stash[SESSION_KEY]
        node.workerinput["pbs_seed"] = session.run_seed
        node.workerinput["pbs_demos"] = session.n_demos
        journal = node.config.stash.get(JOURNAL_KEY, None)
        node.workerinput["pbs_journal"] = (
            None if journal is None else [str(journal.root), journal.run]
        )
        node.workerinput["pbs_random_seed"] = session.random_seed
        node.workerinput["pbs_seed_was_random"] = session.seed_was_random
        early = node.config.stash.get(EARLY_DIR_KEY, None)
        node.workerinput["pbs_early_dir"] = None if early is None else str(early)


def pytest_report_header(config: pytest.Config) -> str:
    seed = config.stash[SESSION_KEY].run_seed
    return f"pbs: seed {seed} (reproduce with --pbs-seed={seed})"


def _marker_kwargs(marker: pytest.Mark, test_name: str) -> dict[str, Any]:
    kwargs = dict(marker.kwargs)
    if marker.args:
        if len(marker.args) > 1 or "workspace" in kwargs:
            raise PbsInputError(
                f"@pytest.mark.pbs of {test_name} takes one positional argument (workspace)"
            )
        kwargs["workspace"] = marker.args[0]
    return kwargs


def cell_id(row: int, col: int, arm: str, early_stage: int = 0) -> str:
    """The plugin's part of an item id: ``r2c3`` (``r2c3_control`` in the control arm;
    ``s2-r2c3`` for stage 2 of ``--pbs-early-stop``)."""
    stage = f"{_EARLY_STAGE}{early_stage}-" if early_stage else ""
    return f"{stage}r{row}c{col}" + ("_control" if arm == "control" else "")


# trylast: after @pytest.mark.parametrize, so the cell id is the last part of every item id
@pytest.hookimpl(trylast=True)
def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    marker = metafunc.definition.get_closest_marker("pbs")
    if marker is None:
        return
    name = metafunc.definition.nodeid
    config = metafunc.config
    journal = config.stash.get(JOURNAL_KEY, None)
    try:
        if "pbs_cell" not in metafunc.fixturenames:
            raise PbsInputError(f"{name} is marked pbs but does not use the pbs_cell fixture")
        session = config.stash[SESSION_KEY]
        settings = resolve_settings(
            _marker_kwargs(marker, name),
            config.stash[SESSION_VALUES_KEY],
            {},
            name,
            session_random_seed=session.random_seed,
            seed_was_random=session.seed_was_random,
        )
        gated = config.getoption("pbs_baseline") is not None
        if gated or config.getoption("pbs_compare") is not None:
            _check_baselines(config, name, settings)
        if settings.strategy != "uniform" and _report_dir(config) is None:
            from pytest_pbs.core.search import get_strategy

            if get_strategy(settings.strategy).n_stages > 1:
                raise PbsInputError(
                    f"strategy {settings.strategy!r} of {name} runs in stages, one per pytest "
                    "run; give --pbs-report=DIR so the stages' rollouts are kept between runs"
                )
        if journal is not None and journal.resume:
            _check_journal_headers(journal, name, settings)
        if settings.early_stop:
            _check_early_stop(config, name, gated)
            if settings.factors:
                raise PbsInputError(
                    f"early stop of {name} cannot be combined with factors= (each level "
                    "combination is a test of its own, compared at the end): drop one of them"
                )
    except PbsInputError as exc:
        raise pytest.Collector.CollectError(f"{_ERROR_PREFIX} {exc}") from None
    if not settings.early_stop and _early_stop_run_wide(config):
        warnings.warn(
            f"pytest-pbs: {name} runs at its full budget: early stop does not apply to a test "
            "with factor axes or a staged strategy of its own",
            stacklevel=1,
        )
    config.stash[SETTINGS_KEY][name] = settings
    arms = ["distractor", "control"] if config.getoption("pbs_control") else ["distractor"]
    cells: list[tuple[Any, ...]]
    if settings.early_stop:
        from pytest_pbs.core.stats.sequential import stage_bounds

        # stage-major: every cell gets its first rollouts before any cell gets more
        n_stages = len(stage_bounds(settings.k, settings.early_stop))
        cells = [
            (r, c, "distractor", stage)
            for stage in range(1, n_stages + 1)
            for r in range(settings.grid)
            for c in range(settings.grid)
        ]
    else:
        cells = [
            (r, c, arm) for arm in arms for r in range(settings.grid) for c in range(settings.grid)
        ]
    ids = [cell_id(*cell) for cell in cells]
    if settings.factors:
        # one item per (level combination, cell); the cell id stays the last part of the id
        from pytest_pbs.core.factors import level_combinations, level_id

        combos = level_combinations(settings.factors)
        metafunc.parametrize(
            LEVELS_FIXTURE, combos, ids=[level_id(c) for c in combos], indirect=True
        )
    metafunc.parametrize("pbs_cell", cells, ids=ids, indirect=True, scope="function")


def _early_stop_run_wide(config: pytest.Config) -> bool:
    """Whether ``--pbs-early-stop`` or ini ``pbs_early_stop`` asks it of every test (the
    session values are parsed by the option's own parser: a stage count, 0 for off)."""
    return bool(config.stash[SESSION_VALUES_KEY].get("early_stop"))


def _check_early_stop(config: pytest.Config, name: str, gated: bool) -> None:
    """Refuse what ``--pbs-early-stop`` cannot run with (each message says why)."""
    clash = None
    if config.getoption("pbs_control"):
        clash = "--pbs-control (the control arm is not staged)"
    elif gated or config.getoption("pbs_compare") is not None:
        clash = "--pbs-baseline / --pbs-compare (the baseline gate is not a sequential test)"
    elif config.stash[EXECUTOR_SETTINGS_KEY].name != "process":
        clash = "--pbs-executor=ray (its first item submits every cell of the test at once)"
    elif config.getoption("pbs_resume"):
        clash = "--pbs-resume (stages are decided within one run)"
    if clash is not None:
        raise PbsInputError(
            f"early stop of {name} cannot be combined with {clash}: drop one of them"
        )


def _test_key(item: pytest.Item) -> str:
    definition = f"{item.parent.nodeid}::{getattr(item, 'originalname', item.name)}"  # type: ignore[union-attr]
    callspec = getattr(item, "callspec", None)
    if callspec is None:
        return definition
    full = callspec.id
    own = cell_id(*callspec.params["pbs_cell"]) if "pbs_cell" in callspec.params else ""
    # strip only the plugin's own (last) id part: a user's id may look like "r0c0" too
    rest = full[: -len(own)].removesuffix("-") if own and full.endswith(own) else full
    return f"{definition}[{rest}]" if rest else definition


#: The internal fixture a test with ``factors=`` is parametrised over (its level combinations).
LEVELS_FIXTURE = "_pbs_levels"


@pytest.fixture
def _pbs_levels(request: pytest.FixtureRequest) -> dict[str, Any]:
    """The item's factor levels (``{}`` for a test without ``factors=``)."""
    return dict(getattr(request, "param", {}))


@pytest.fixture
def pbs_cell(request: pytest.FixtureRequest, _pbs_levels: dict[str, Any]) -> PbsCell:
    """The grid cell this item of a pbs-marked test covers (see :class:`pytest_pbs.PbsCell`)."""
    item = request.node
    if not hasattr(request, "param"):
        raise pytest.UsageError(
            f"{_ERROR_PREFIX} the pbs_cell fixture of {item.nodeid} needs @pytest.mark.pbs(...)"
        )
    row, col, arm, *rest = request.param
    early_stage = int(rest[0]) if rest else 0
    if early_stage > 1:
        _skip_if_settled(request.config, _test_key(item), early_stage)
    cell = _make_cell(item, row, col, arm, early_stage)
    journal = request.config.stash.get(JOURNAL_KEY, None)
    if journal is not None:
        cell.attach_journal(journal.cell(cell.test_key, cell.settings.to_json(), arm, cell.stage))
    cell.cache = _factory_cache(request.config)
    executor = request.config.stash.get(EXECUTOR_KEY, None)
    if executor is not None:
        cell.executor = executor
        cell.plan = functools.partial(_plan_test, request.session)
    item.stash[CELL_KEY] = cell
    return cell


def _skip_if_settled(config: pytest.Config, key: str, stage: int) -> None:
    """Skip an early-stop item whose test's verdict an earlier stage settled.

    Under xdist the item first waits (at most ``WAIT_SECONDS``) for the previous stage's
    decision, so that what runs does not depend on ``-n``; in one process that decision is
    already made when the item starts.
    """
    from pytest_pbs.results.early_stop import WAIT_SECONDS, DecisionBoard

    root = config.stash.get(EARLY_DIR_KEY, None)
    if root is None:
        return
    stopped = DecisionBoard(root).wait(key, stage, WAIT_SECONDS if _is_worker(config) else 0.0)
    if stopped is not None:
        pytest.skip(f"not needed: the early-stop verdict was settled at stage {stopped}")


def _make_cell(item: pytest.Item, row: int, col: int, arm: str, early_stage: int = 0) -> PbsCell:
    """The :class:`PbsCell` of a cell item (its positions drawn lazily)."""
    definition = f"{item.parent.nodeid}::{getattr(item, 'originalname', item.name)}"  # type: ignore[union-attr]
    settings = item.config.stash[SETTINGS_KEY][definition]
    key = _test_key(item)
    if early_stage:
        from pytest_pbs.core.stats.sequential import stage_bounds

        k_range = stage_bounds(settings.k, settings.early_stop)[early_stage - 1]
        return PbsCell(row, col, settings, key, arm, early_stage=early_stage, k_range=k_range)
    if settings.strategy == "uniform":
        callspec = getattr(item, "callspec", None)
        levels = callspec.params.get(LEVELS_FIXTURE, {}) if callspec is not None else {}
        return PbsCell(row, col, settings, key, arm, factors=levels)
    plan = _stage_plan(item.config, key, settings)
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


def _plan_test(session: pytest.Session, key: str) -> list[Any]:
    """The :class:`~pytest_pbs.run.executors.CellWork` of every cell item of test ``key`` in this
    session, in run order (what an executor submits when the test's first item runs)."""
    works = []
    for item in session.items:
        callspec = getattr(item, "callspec", None)
        param = callspec.params.get("pbs_cell") if callspec is not None else None
        if param is None or _test_key(item) != key:
            continue
        row, col, arm, *rest = param
        works.append(_make_cell(item, row, col, arm, int(rest[0]) if rest else 0).work())
    return works


def _executor_settings(config: pytest.Config) -> Any:
    """``--pbs-executor`` and the ``--pbs-ray-*`` options, validated (command line > ini)."""
    from pytest_pbs.run.executors import executor_settings

    raw: dict[str, tuple[object, str]] = {}
    for name in ("executor", "ray_address", "ray_cpus", "ray_gpus", "ray_actors"):
        flag = "--pbs-" + name.replace("_", "-")
        value, where = config.getoption(f"pbs_{name}"), f"command-line option {flag}"
        if value is None:
            value, where = config.getini(f"pbs_{name}"), f"ini option pbs_{name}"
        raw[name] = (value, where)
    settings = executor_settings(raw)
    workers = config.getoption("numprocesses", None)
    if settings.name == "ray" and workers not in (None, 0, "0"):
        raise PbsInputError(
            f"--pbs-executor=ray cannot be combined with -n {workers}: the Ray executor runs "
            "every cell's rollouts on its actors from one pytest process (the first item of a "
            "test submits all its cells), so xdist workers would each submit the whole test "
            "again; drop -n (or use -n 0) and size the pool with --pbs-ray-cpus / "
            "--pbs-ray-actors"
        )
    return settings


class _ExecutorStart:
    """Starts the executor of ``--pbs-executor`` in a thread from ``pytest_configure``, so
    that the cluster and its actors come up while pytest collects."""

    def __init__(self, config: pytest.Config, settings: Any) -> None:
        self.executor: Any = None
        self.error: BaseException | None = None
        temp = os.environ.get("RAY_TMPDIR") or str(config.rootpath / ".pbs" / "ray")
        self._args = (settings, Path(temp), [config.rootpath])
        self._ready = threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._start, name="pbs-executor-start", daemon=True)
        self._thread.start()

    def _start(self) -> None:
        from pytest_pbs.run.executors.ray_executor import RayExecutor

        settings, temp, roots = self._args
        try:
            self.executor = RayExecutor(settings, temp, local_paths=roots)
        except BaseException as exc:  # handed to the main thread in result()
            self.error = exc
            self._ready.set()
            return
        self._ready.set()
        # Ray's processes die with the thread that started them (PR_SET_PDEATHSIG): this
        # thread lives until the executor is closed.
        self._closed.wait()

    def close(self) -> None:
        """Close the executor (if it started) and let the starting thread end."""
        self._ready.wait()
        try:
            if self.executor is not None:
                self.executor.close()
        finally:
            self._closed.set()
            self._thread.join(timeout=30)

    def result(self) -> Any:
        """The started executor; a usage error if it could not start."""
        from pytest_pbs.errors import PbsMissingExtraError

        self._ready.wait()
        if isinstance(self.error, (PbsInputError, PbsMissingExtraError)):
            raise pytest.UsageError(f"{_ERROR_PREFIX} {self.error}")
        if self.error is not None:
            raise self.error
        return self.executor


def _start_executor(config: pytest.Config) -> None:
    """From ``pytest_configure`` of the process that runs the items: start a non-default
    executor in the background (never for ``--collect-only``)."""
    settings = config.stash[EXECUTOR_SETTINGS_KEY]
    if settings.name != "process" and not config.option.collectonly:
        config.stash[EXECUTOR_START_KEY] = _ExecutorStart(config, settings)


@pytest.hookimpl(tryfirst=True)
def pytest_runtestloop(session: pytest.Session) -> None:
    """Wait for the executor of ``--pbs-executor`` before the first item."""
    start = session.config.stash.get(EXECUTOR_START_KEY, None)
    if start is not None:
        session.config.stash[EXECUTOR_KEY] = start.result()


def _factory_cache(config: pytest.Config) -> Any:
    """The worker process's :class:`~pytest_pbs.run.rollout.FactoryCache` (made on first use)."""
    cache = config.stash.get(FACTORY_CACHE_KEY, None)
    if cache is None:
        from pytest_pbs.run.rollout import FactoryCache

        cache = config.stash[FACTORY_CACHE_KEY] = FactoryCache()
    return cache


def pytest_unconfigure(config: pytest.Config) -> None:
    _close_journal(config)
    early = config.stash.get(EARLY_DIR_KEY, None)
    if early is not None and not _is_worker(config):
        import shutil

        shutil.rmtree(early, ignore_errors=True)
    start = config.stash.get(EXECUTOR_START_KEY, None)
    if start is not None:
        start.close()  # its actors, and the cluster it started
    cache = config.stash.get(FACTORY_CACHE_KEY, None)
    if cache is not None:
        cache.close()  # the scenes' renderers and the policies the tests' factories built


def _report_dir(config: pytest.Config) -> Path | None:
    option = config.getoption("pbs_report") or config.getini("pbs_report")
    return Path(option) if option else None


def _stage_plan(config: pytest.Config, key: str, settings: PbsSettings) -> Any:
    """The (cached) plan of this run's stage of a search strategy for test ``key``."""
    from pytest_pbs.results.emit import report_stem
    from pytest_pbs.results.stages import plan_stage

    plans = config.stash.setdefault(PLANS_KEY, {})
    if key not in plans:
        plans[key] = plan_stage(settings, report_stem(key), _report_dir(config))
    return plans[key]


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    report = yield
    excinfo = call.excinfo if report.when == "call" else None
    if excinfo is not None and excinfo.errisinstance((JournalMismatch, JournalError)):
        # the controller makes these a usage error of the session (exit code 4)
        report.pbs_usage_error = f"{_ERROR_PREFIX} {excinfo.value}"
    cell = item.stash.get(CELL_KEY, None)
    if cell is not None and report.when == "call":
        # A plain attribute survives xdist's report serialisation.
        sent = item.config.stash[TOP_VIEWS_SENT_KEY]
        payload = cell.payload(
            with_top_view=cell.test_key not in sent,
            n_demos=item.config.stash[SESSION_KEY].n_demos,
        )
        cell.close()
        if payload["top_view"] is not None:
            sent.add(cell.test_key)
        report.pbs_cell = payload
        valid = [r for r in payload["records"] if r.get("error") is None]
        # JUnit XML reads the item's user_properties from its teardown report.
        item.user_properties.extend(
            [
                ("pbs_n", len(valid)),
                ("pbs_failures", sum(bool(r["failed"]) for r in valid)),
                ("pbs_errors", len(payload["records"]) - len(valid)),
            ]
        )
    return report


def _load_baselines(config: pytest.Config) -> dict[str, Any]:
    """``key -> Baseline`` from ``--pbs-baseline`` or ``--pbs-compare`` (read once per process;
    workers read them too, to refuse a baseline that cannot gate a test at collection)."""
    cached = config.stash.get(BASELINES_KEY, None)
    if cached is not None:
        return cached
    from pytest_pbs.report.json_report import read_reports
    from pytest_pbs.results.evaluation import Baseline
    from pytest_pbs.results.store import RunStore

    baselines: dict[str, Any] = {}
    baseline = config.getoption("pbs_baseline")
    compare = config.getoption("pbs_compare")
    if baseline is not None and compare is not None:
        raise PbsInputError("--pbs-baseline and --pbs-compare are exclusive: give one")
    if baseline is not None:
        reports = read_reports(Path(baseline))
        for key, report in reports.items():
            baselines[key] = Baseline(report, f"{baseline} ({key})")
    elif compare is not None:
        run = RunStore(Path(config.getoption("pbs_store"))).find(compare or None)
        for key, report in run.tests.items():
            baselines[key] = Baseline(report, f"stored run {run.id}")
    if len(baselines) == 1:
        baselines["*"] = next(iter(baselines.values()))
    config.stash[BASELINES_KEY] = baselines
    return baselines


def _check_baselines(config: pytest.Config, definition: str, settings: PbsSettings) -> None:
    """Refuse at collection a baseline from another grid or workspace, or a malformed one."""
    from pytest_pbs.results.evaluation import check_baseline_fits

    baselines = _load_baselines(config)
    matching = [
        b for key, b in baselines.items() if key == definition or key.startswith(definition + "[")
    ]
    if not matching and "*" in baselines:
        matching = [baselines["*"]]
    for baseline in matching:
        check_baseline_fits(baseline, settings, definition)


def _reproduce(config: pytest.Config, seed: int) -> str:
    """The invocation with its seed made explicit (every other option kept as given)."""
    args = list(config.invocation_params.args)
    kept: list[str] = []
    skip = False
    for arg in args:
        if skip:
            skip = False
            continue
        if arg == "--pbs-seed":
            skip = True
            continue
        if arg.startswith("--pbs-seed="):
            continue
        kept.append(arg)
    return "pytest " + " ".join(shlex.quote(a) for a in [*kept, f"--pbs-seed={seed}"])


class _Controller:
    """Hooks of the process that sees every report: the only process without xdist, else the
    xdist controller. It gathers the payloads and applies the verdict."""

    def __init__(self, config: pytest.Config) -> None:
        self.config = config
        self.state = config.stash[SESSION_KEY]
        self.saved_id: str | None = None
        self.exit_code = 0
        self.progress = Progress()
        self._warm_up: threading.Thread | None = None
        try:
            self._load_gates()
        except PbsInputError as exc:
            raise pytest.UsageError(f"{_ERROR_PREFIX} {exc}") from None

    def _load_gates(self) -> None:
        from pytest_pbs.core.regression import FailExpression

        config = self.config
        self.state.baselines.update(_load_baselines(config))
        expressions = config.getoption("pbs_compare_fail")
        gated = config.getoption("pbs_baseline") is not None
        if expressions and not gated and config.getoption("pbs_compare") is None:
            raise PbsInputError("--pbs-compare-fail needs --pbs-baseline or --pbs-compare")
        self.state.compare_fail = [
            FailExpression.parse(text, "--pbs-compare-fail") for text in expressions
        ]

    @pytest.hookimpl
    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        error = getattr(report, "pbs_usage_error", None)
        if error and error not in self.state.usage_errors:
            self.state.usage_errors.append(error)
        payload = getattr(report, "pbs_cell", None)
        if payload is None or report.when != "call":
            if report.when == "setup" and not report.passed:
                self._early_mark(report.nodeid)
            return
        self.state.add(payload)
        self.progress.add(payload["records"])
        if payload.get("early_stage"):
            self._early_advance(payload["key"])
        reporter = self.config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None and self.config.get_verbosity() >= 0 and self.progress.due():
            # xdist's controller prints dots without tracking the line, so start a fresh one
            reporter.ensure_newline()
            if self.config.pluginmanager.hasplugin("dsession"):
                reporter.write("\n")
            reporter.write_line(self.progress.line())

    def _early_mark(self, nodeid: str) -> bool:
        """An early-stop stage item ended without a payload: count it as reported."""
        parsed = _parse_cell_item(nodeid)
        if parsed is None or not parsed[4]:
            return False
        key, row, col, _, stage = parsed
        self.state.mark_early(key, stage, (row, col))
        self._early_advance(key)
        return True

    def _early_advance(self, key: str) -> None:
        """Decide the stages of ``key`` that are complete and publish the decisions."""
        from pytest_pbs.results.early_stop import DecisionBoard

        tracker = self.state.early.get(key)
        root = self.config.stash.get(EARLY_DIR_KEY, None)
        if tracker is None or root is None:
            return
        try:
            changed = tracker.advance()
        except Exception as exc:  # the run goes on at full budget; the error is reported
            self.state.warnings.append(
                f"pytest-pbs: the early-stop decision of {key} failed ({type(exc).__name__}: "
                f"{exc}); the remaining stages run"
            )
            return
        if changed:
            DecisionBoard(root).publish(key, len(tracker.looks), tracker.stopped_at)

    @pytest.hookimpl(optionalhook=True)
    def pytest_handlecrashitem(self, crashitem: str, report: Any, sched: Any) -> None:
        """xdist lost a worker while it ran ``crashitem``: that cell's unfinished rollouts
        become "worker crashed" error outcomes, its finished ones come from the journal."""
        if self._early_mark(crashitem):
            self.state.warnings.append(
                f"pytest-pbs: a worker crashed in {crashitem}; that stage's cell is reported "
                "missing"
            )
            return
        payload, warning = _crash_payload(self.config, self.state, crashitem, report)
        if warning:
            self.state.warnings.append(warning)
        if payload is not None:
            self.state.add(payload)
            self.progress.add(payload["records"])

    @pytest.hookimpl
    def pytest_collection_finish(self, session: pytest.Session) -> None:
        self.progress.total_cells = sum(bool(_CELL_ITEM.search(i.nodeid)) for i in session.items)

    @pytest.hookimpl(optionalhook=True)
    def pytest_xdist_node_collection_finished(self, node: Any, ids: list[str]) -> None:
        # every worker collects the same items; count them once
        self.progress.total_cells = sum(bool(_CELL_ITEM.search(i)) for i in ids)
        if self.progress.total_cells and self._warm_up is None:
            # the workers run the rollouts: meanwhile the idle controller imports what its
            # session end (the one part of the run no worker shares) would import first
            self._warm_up = warm_up_session_end(_report_dir(self.config) is not None)

    @pytest.hookimpl
    def pytest_collectreport(self, report: pytest.CollectReport) -> None:
        if report.failed and _ERROR_PREFIX in str(report.longrepr):
            self.state.usage_errors.append(str(report.longrepr))

    # tryfirst: the verdicts must reach JUnit's test-suite properties before it writes the file
    @pytest.hookimpl(tryfirst=True)
    def pytest_sessionfinish(self, session: pytest.Session, exitstatus: int) -> None:
        config = self.config
        # every worker is done: they exit while the reports below are written
        releasing = release_xdist_workers(config) if self.progress.total_cells else None
        if self._warm_up is not None:
            self._warm_up.join(timeout=60)
        report_dir = _report_dir(config)
        command = "pytest " + " ".join(shlex.quote(a) for a in config.invocation_params.args)
        try:
            results = self.state.finish(report_dir, command)
        finally:
            if releasing is not None:  # before xdist's own teardown runs
                releasing.join()
        name = config.getoption("pbs_save")
        if results and (name is not None or config.getoption("pbs_autosave")):
            from pytest_pbs.results.store import RunStore

            try:
                saved = RunStore(Path(config.getoption("pbs_store"))).save(
                    {r.evaluation.key: r.evaluation.report for r in results}, name or None
                )
            except OSError as exc:
                self.state.write_errors.append(f"pytest-pbs: cannot save this run ({exc})")
            else:
                self.saved_id = saved.id
        self._junit_properties(results)
        if self.state.usage_errors:
            session.exitstatus = pytest.ExitCode.USAGE_ERROR
        elif session.exitstatus == 0 and (
            self.state.write_errors or any(not r.evaluation.verdict.passed for r in results)
        ):
            session.exitstatus = pytest.ExitCode.TESTS_FAILED
        self.exit_code = int(session.exitstatus)

    def _junit_properties(self, results: list[Any]) -> None:
        """Per pbs test: verdict, FR, scan p and every cell's LLR as JUnit suite properties."""
        results = [r.evaluation for r in results]
        junit = next(
            (
                p
                for p in self.config.pluginmanager.get_plugins()
                if callable(getattr(p, "add_global_property", None))
            ),
            None,
        )
        if junit is None:
            return
        for result in results:
            key, analysis, verdict = result.key, result.analysis, result.verdict
            junit.add_global_property(f"pbs[{key}].verdict", "PASS" if verdict.passed else "FAIL")
            junit.add_global_property(f"pbs[{key}].reasons", "; ".join(verdict.reasons))
            junit.add_global_property(f"pbs[{key}].fr", analysis.fr)
            junit.add_global_property(f"pbs[{key}].scan_p", analysis.scan_p)
            junit.add_global_property(f"pbs[{key}].region_llr", analysis.region_llr)
            for cell in analysis.cells:
                junit.add_global_property(
                    f"pbs[{key}].r{cell.row}c{cell.col}",
                    f"n={cell.n} failures={cell.failures} llr={cell.llr:.4f}",
                )

    @pytest.hookimpl
    def pytest_terminal_summary(self, terminalreporter: Any) -> None:
        from pytest_pbs.report.terminal import format_summary, leaf_region_lines

        state = self.state
        if not state.results and not state.usage_errors and not state.write_errors:
            return
        terminalreporter.write_sep("=", "positional blind spots")
        for error in [*state.usage_errors, *state.write_errors]:
            terminalreporter.write_line(error, red=True)
        for done in state.results:
            result = done.evaluation
            reproduce = _reproduce(self.config, result.settings.seed)
            text = format_summary(
                result.key,
                result.analysis,
                result.verdict,
                reproduce,
                gate=result.report.get("baseline"),
                control=result.control,
            )
            for line in [*text.splitlines(), *leaf_region_lines(result.report)]:
                terminalreporter.write_line(line)
            if result.stage_note:
                terminalreporter.write_line(f"  {result.stage_note}", yellow=True)
            early = result.report.get("early_stop")
            if early:
                from pytest_pbs.report.terminal import early_stop_line

                terminalreporter.write_line(f"  {early_stop_line(early)}", bold=True)
            for path in done.files:
                terminalreporter.write_line(f"  wrote {path}")
        if state.factor_results:
            from pytest_pbs.report.factors import factor_summary_lines

        for factor in state.factor_results:
            for line in factor_summary_lines(factor.document):
                terminalreporter.write_line(line)
            for path in factor.files:
                terminalreporter.write_line(f"  wrote {path}")
            for warning in factor.warnings:
                terminalreporter.write_line(warning, yellow=True)
        for warning in state.warnings:
            terminalreporter.write_line(warning, yellow=True)
        if state.index is not None:
            terminalreporter.write_line(f"  wrote {state.index}")
        if self.saved_id:
            terminalreporter.write_line(f"pytest-pbs: saved this run as {self.saved_id}")
        failed = [r for r in state.results if not r.evaluation.verdict.passed]
        if failed:
            terminalreporter.write_line(
                f"pytest-pbs: {len(failed)} of {len(state.results)} pbs test(s) FAILED the gate "
                f"(exit code {self.exit_code})",
                red=True,
                bold=True,
            )
        elif state.results:
            terminalreporter.write_line(
                f"pytest-pbs: {len(state.results)} pbs test(s) passed the gate", green=True
            )


# ---------------------------------------------------------------- journal, resume, crashes
def _configure_reliability(config: pytest.Config) -> None:
    """The journal of this process, ``--pbs-rollout-timeout``, ``--pbs-max-error-rate`` and
    ``--pbs-allow-pickle`` (see :mod:`pytest_pbs.run.journal` and
    :mod:`pytest_pbs.run.deadline`)."""
    import os
    import uuid

    from pytest_pbs.options import DEFAULT_MAX_ERROR_RATE, parse_session_float
    from pytest_pbs.policies.weights import ALLOW_PICKLE_ENV
    from pytest_pbs.run.deadline import set_default_timeout

    def raw(name: str) -> tuple[Any, str]:
        value = config.getoption(f"pbs_{name}")
        flag = "--pbs-" + name.replace("_", "-")
        if value is not None:
            return value, f"command-line option {flag}"
        return config.getini(f"pbs_{name}"), f"ini option pbs_{name}"

    timeout, where = raw("rollout_timeout")
    set_default_timeout(
        None
        if timeout in (None, "")
        else parse_session_float(timeout, where, "rollout_timeout", rate=False)
    )
    rate, where = raw("max_error_rate")
    config.stash[SESSION_KEY].max_error_rate = (
        DEFAULT_MAX_ERROR_RATE
        if rate in (None, "")
        else parse_session_float(rate, where, "max_error_rate", rate=True)
    )
    if config.getoption("pbs_allow_pickle"):
        os.environ[ALLOW_PICKLE_ENV] = "1"
    resume = bool(config.getoption("pbs_resume"))
    config.stash[JOURNAL_TEMP_KEY] = None
    context: JournalContext | None = None
    if _is_worker(config):
        shipped = config.workerinput.get("pbs_journal")  # type: ignore[attr-defined]
        if shipped is not None:
            worker = str(config.workerinput["workerid"])  # type: ignore[attr-defined]
            context = JournalContext(Path(shipped[0]), str(shipped[1]), worker, resume)
    else:
        report_dir = _report_dir(config)
        if resume and report_dir is None:
            raise PbsInputError(
                "--pbs-resume needs --pbs-report=DIR: the journal of the interrupted run lives "
                "in that directory"
            )
        run = uuid.uuid4().hex
        if report_dir is not None:  # checked writable in pytest_configure
            context = JournalContext(report_dir, run, "main", resume)
            if resume:
                config.stash[SESSION_KEY].warnings.append(_resume_note(report_dir))
        elif getattr(config.option, "dist", "no") != "no":
            # under xdist a crashed worker's finished rollouts are read back from a journal
            import tempfile

            temp = Path(tempfile.mkdtemp(prefix="pytest-pbs-journal-"))
            config.stash[JOURNAL_TEMP_KEY] = temp
            context = JournalContext(temp, run, "main", False)
    config.stash[JOURNAL_KEY] = context


def _resume_note(report_dir: Path) -> str:
    """What ``--pbs-resume`` found in the report directory's journals."""
    from pytest_pbs.run.journal import read_journal_file

    files = [read_journal_file(p) for p in sorted(report_dir.glob("*.journal/*.jsonl"))]
    done = sum(not e.record.is_error for f in files for e in f.entries)
    torn = sum(f.torn for f in files)
    return (
        f"pytest-pbs: --pbs-resume found {done} finished rollout(s) in {len(files)} journal "
        f"file(s) under {report_dir}" + (f" ({torn} torn line(s) dropped)" if torn else "")
    )


def _check_journal_headers(journal: JournalContext, name: str, settings: PbsSettings) -> None:
    from pytest_pbs.run.journal import check_settings, journal_headers

    for path, header in journal_headers(journal.root, name):
        if header.get("run") != journal.run:
            check_settings(path, header, settings.to_json())


def _close_journal(config: pytest.Config) -> None:
    """Close this process's journal files and remove a session temporary journal."""
    journal = config.stash.get(JOURNAL_KEY, None)
    if journal is not None:
        journal.close()
    temp = config.stash.get(JOURNAL_TEMP_KEY, None)
    if temp is not None:
        import shutil

        shutil.rmtree(temp, ignore_errors=True)


# the plugin's own id part is the last one of an item's id (a user's id may look alike)
_CELL_PARAM = re.compile(r"(?:^|-)(?:s(\d+)-)?r(\d+)c(\d+)(_control)?$")


def _parse_cell_item(nodeid: str) -> tuple[str, int, int, str, int] | None:
    """``(test key, row, col, arm, early-stop stage)`` of a cell item's node id, or None."""
    definition, _, params = nodeid.partition("[")
    params = params.removesuffix("]")
    found = _CELL_PARAM.search(params)
    if found is None:
        return None
    rest = params[: found.start()]
    key = f"{definition}[{rest}]" if rest else definition
    stage = int(found.group(1)) if found.group(1) else 0
    arm = "control" if found.group(4) else "distractor"
    return key, int(found.group(2)), int(found.group(3)), arm, stage


def _exit_reason(node: Any) -> str:
    """ "worker gw1 crashed (signal SIGSEGV)": the worker process's fate, as far as known."""
    import signal

    name = getattr(getattr(node, "gateway", None), "id", "?")
    popen = getattr(getattr(getattr(node, "gateway", None), "_io", None), "popen", None)
    code: int | None = None
    if popen is not None:
        try:
            code = popen.wait(timeout=5)
        except Exception:
            code = None
    if code is None:
        return f"worker {name} crashed (exit status unknown)"
    if code < 0:
        try:
            return f"worker {name} crashed (signal {signal.Signals(-code).name})"
        except ValueError:
            return f"worker {name} crashed (signal {-code})"
    return f"worker {name} crashed (exit code {code})"


def _crash_payload(
    config: pytest.Config, state: PbsSession, nodeid: str, report: Any
) -> tuple[Any, str | None]:
    """The payload of a crashed cell item (or None) and a warning when it cannot be built."""
    from pytest_pbs.run.journal import crash_payload, journal_dir, read_journal

    definition, _, params = nodeid.partition("[")
    params = params.removesuffix("]")
    found = _CELL_PARAM.search(params)
    journal = config.stash.get(JOURNAL_KEY, None)
    if found is None or journal is None:
        return None, None
    rest = params[: found.start()]
    key = f"{definition}[{rest}]" if rest else definition
    row, col = int(found.group(2)), int(found.group(3))
    arm = "control" if found.group(4) else "distractor"
    node = getattr(report, "node", None)
    reason = _exit_reason(node)
    others = state.payloads.get(key) or state.control_payloads.get(key) or {}
    known = next(iter(others.values()), None)
    payload = crash_payload(
        read_journal(journal_dir(journal.root, key)),
        key=key,
        row=row,
        col=col,
        arm=arm,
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
    return payload, f"pytest-pbs: {reason} in {nodeid}; its unfinished rollouts are errors"
