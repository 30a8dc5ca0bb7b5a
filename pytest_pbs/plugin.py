"""The pytest plugin: options -> settings, pbs tests -> one item per cell, records -> session.

Only translation between pytest and the core lives here; the statistics run in
:mod:`pytest_pbs.core` through :class:`pytest_pbs.session.PbsSession`.
"""

from __future__ import annotations

import functools
import os
import re
import shlex
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from pytest_pbs.cell import PbsCell
from pytest_pbs.core.defaults import DEFAULT_DEMOS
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
from pytest_pbs.session import PbsSession

SESSION_KEY = pytest.StashKey[PbsSession]()
SESSION_VALUES_KEY = pytest.StashKey[Mapping[str, Any]]()
SETTINGS_KEY = pytest.StashKey[dict[str, PbsSettings]]()
CELL_KEY = pytest.StashKey[PbsCell]()
PLANS_KEY = pytest.StashKey[dict[str, Any]]()
#: Test keys whose scene top view this process has already sent to the controller.
TOP_VIEWS_SENT_KEY = pytest.StashKey[set[str]]()
#: This process's scenes and policies for ``pbs_cell.run``, built once from their factories.
FACTORY_CACHE_KEY = pytest.StashKey[Any]()
#: The session's executor options, and the executor itself once started (``--pbs-executor``).
EXECUTOR_SETTINGS_KEY = pytest.StashKey[Any]()
EXECUTOR_KEY = pytest.StashKey[Any]()
EXECUTOR_START_KEY = pytest.StashKey[Any]()

_CELL_ID = re.compile(r"(?:^|-)r\d+c\d+(?:_control)?(?=-|$)")
_CELL_ITEM = re.compile(r"[\[-]r\d+c\d+(?:_control)?[\]-]")
_ERROR_PREFIX = "pytest-pbs:"


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("pbs", "positional blind spots (pytest-pbs)")
    register_options(group.addoption, parser.addini)


def _is_worker(config: pytest.Config) -> bool:
    return hasattr(config, "workerinput")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", MARKER_HELP)
    values: dict[str, Any] = {}
    try:
        for spec in OPTIONS:
            raw = config.getoption(f"pbs_{spec.name}")
            where = f"command-line option {spec.flag}"
            if raw is None:
                raw, where = config.getini(spec.ini), f"ini option {spec.ini}"
            values[spec.name] = None if raw in (None, "") else spec.parse(raw, where, spec.name)
    except PbsInputError as exc:
        raise pytest.UsageError(f"{_ERROR_PREFIX} {exc}") from None
    n_demos = DEFAULT_DEMOS
    try:
        demos = config.getoption("pbs_demos")
        if demos is not None:
            n_demos = parse_positive_int(demos, "command-line option --pbs-demos", "demos")
    except PbsInputError as exc:
        raise pytest.UsageError(f"{_ERROR_PREFIX} {exc}") from None
    if _is_worker(config):
        workerinput = config.workerinput  # type: ignore[attr-defined]
        values["seed"] = workerinput["pbs_seed"]
        n_demos = int(workerinput.get("pbs_demos", n_demos))
    elif values["seed"] is None:
        values["seed"] = next(s.default for s in OPTIONS if s.name == "seed")
    config.stash[SESSION_VALUES_KEY] = values
    config.stash[SETTINGS_KEY] = {}
    config.stash[SESSION_KEY] = PbsSession(run_seed=int(values["seed"]), n_demos=n_demos)
    config.stash[TOP_VIEWS_SENT_KEY] = set()
    try:
        config.stash[EXECUTOR_SETTINGS_KEY] = _executor_settings(config)
    except PbsInputError as exc:
        raise pytest.UsageError(f"{_ERROR_PREFIX} {exc}") from None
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


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    marker = metafunc.definition.get_closest_marker("pbs")
    if marker is None:
        return
    name = metafunc.definition.nodeid
    config = metafunc.config
    try:
        if "pbs_cell" not in metafunc.fixturenames:
            raise PbsInputError(f"{name} is marked pbs but does not use the pbs_cell fixture")
        settings = resolve_settings(
            _marker_kwargs(marker, name), config.stash[SESSION_VALUES_KEY], {}, name
        )
        if settings.strategy != "uniform" and _report_dir(config) is None:
            from pytest_pbs.core.search import get_strategy

            if get_strategy(settings.strategy).n_stages > 1:
                raise PbsInputError(
                    f"strategy {settings.strategy!r} of {name} runs in stages, one per pytest "
                    "run; give --pbs-report=DIR so the stages' rollouts are kept between runs"
                )
    except PbsInputError as exc:
        raise pytest.Collector.CollectError(f"{_ERROR_PREFIX} {exc}") from None
    config.stash[SETTINGS_KEY][name] = settings
    arms = ["distractor", "control"] if config.getoption("pbs_control") else ["distractor"]
    cells = [
        (r, c, arm) for arm in arms for r in range(settings.grid) for c in range(settings.grid)
    ]
    ids = [f"r{r}c{c}" + ("_control" if arm == "control" else "") for r, c, arm in cells]
    metafunc.parametrize("pbs_cell", cells, ids=ids, indirect=True, scope="function")


def _test_key(item: pytest.Item) -> str:
    definition = f"{item.parent.nodeid}::{getattr(item, 'originalname', item.name)}"  # type: ignore[union-attr]
    callspec = getattr(item, "callspec", None)
    rest = _CELL_ID.sub("", callspec.id).strip("-") if callspec is not None else ""
    return f"{definition}[{rest}]" if rest else definition


@pytest.fixture
def pbs_cell(request: pytest.FixtureRequest) -> PbsCell:
    """The grid cell this item of a pbs-marked test covers (see :class:`pytest_pbs.PbsCell`)."""
    item = request.node
    if not hasattr(request, "param"):
        raise pytest.UsageError(
            f"{_ERROR_PREFIX} the pbs_cell fixture of {item.nodeid} needs @pytest.mark.pbs(...)"
        )
    row, col, arm = request.param
    cell = _make_cell(item, row, col, arm)
    cell.cache = _factory_cache(request.config)
    executor = request.config.stash.get(EXECUTOR_KEY, None)
    if executor is not None:
        cell.executor = executor
        cell.plan = functools.partial(_plan_test, request.session)
    item.stash[CELL_KEY] = cell
    return cell


def _make_cell(item: pytest.Item, row: int, col: int, arm: str) -> PbsCell:
    """The :class:`PbsCell` of a cell item (its positions drawn lazily)."""
    definition = f"{item.parent.nodeid}::{getattr(item, 'originalname', item.name)}"  # type: ignore[union-attr]
    settings = item.config.stash[SETTINGS_KEY][definition]
    key = _test_key(item)
    if settings.strategy == "uniform":
        return PbsCell(row, col, settings, key, arm)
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
    """The :class:`~pytest_pbs.executors.CellWork` of every cell item of test ``key`` in this
    session, in run order (what an executor submits when the test's first item runs)."""
    works = []
    for item in session.items:
        callspec = getattr(item, "callspec", None)
        param = callspec.params.get("pbs_cell") if callspec is not None else None
        if param is None or _test_key(item) != key:
            continue
        row, col, arm = param
        works.append(_make_cell(item, row, col, arm).work())
    return works


def _executor_settings(config: pytest.Config) -> Any:
    """``--pbs-executor`` and the ``--pbs-ray-*`` options, validated (command line > ini)."""
    from pytest_pbs.executors import executor_settings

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
        from pytest_pbs.executors.ray_executor import RayExecutor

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
    """The worker process's :class:`~pytest_pbs.rollout.FactoryCache` (made on first use)."""
    cache = config.stash.get(FACTORY_CACHE_KEY, None)
    if cache is None:
        from pytest_pbs.rollout import FactoryCache

        cache = config.stash[FACTORY_CACHE_KEY] = FactoryCache()
    return cache


def pytest_unconfigure(config: pytest.Config) -> None:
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
    from pytest_pbs.emit import report_stem
    from pytest_pbs.stages import plan_stage

    plans = config.stash.setdefault(PLANS_KEY, {})
    if key not in plans:
        plans[key] = plan_stage(settings, report_stem(key), _report_dir(config))
    return plans[key]


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    report = yield
    cell = item.stash.get(CELL_KEY, None)
    if cell is not None and report.when == "call":
        # A plain attribute survives xdist's report serialisation.
        sent = item.config.stash[TOP_VIEWS_SENT_KEY]
        payload = cell.payload(
            with_top_view=cell.test_key not in sent,
            n_demos=item.config.stash[SESSION_KEY].n_demos,
        )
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


class _Controller:
    """Hooks of the process that sees every report: the only process without xdist, else the
    xdist controller. It gathers the payloads and applies the verdict."""

    def __init__(self, config: pytest.Config) -> None:
        self.config = config
        self.state = config.stash[SESSION_KEY]
        self.saved_id: str | None = None
        self.progress = Progress()
        try:
            self._load_gates()
        except PbsInputError as exc:
            raise pytest.UsageError(f"{_ERROR_PREFIX} {exc}") from None

    def _load_gates(self) -> None:
        from pytest_pbs.core.regression import FailExpression
        from pytest_pbs.evaluation import Baseline
        from pytest_pbs.report.json_report import read_reports
        from pytest_pbs.store import RunStore

        config = self.config
        baseline = config.getoption("pbs_baseline")
        compare = config.getoption("pbs_compare")
        if baseline is not None and compare is not None:
            raise PbsInputError("--pbs-baseline and --pbs-compare are exclusive: give one")
        if baseline is not None:
            reports = read_reports(Path(baseline))
            for key, report in reports.items():
                self.state.baselines[key] = Baseline(report, f"{baseline} ({key})")
            if len(reports) == 1:
                self.state.baselines["*"] = next(iter(self.state.baselines.values()))
        elif compare is not None:
            run = RunStore(Path(config.getoption("pbs_store"))).find(compare or None)
            for key, report in run.tests.items():
                self.state.baselines[key] = Baseline(report, f"stored run {run.id}")
            if len(run.tests) == 1:
                self.state.baselines["*"] = next(iter(self.state.baselines.values()))
        expressions = config.getoption("pbs_compare_fail")
        if expressions and baseline is None and compare is None:
            raise PbsInputError("--pbs-compare-fail needs --pbs-baseline or --pbs-compare")
        self.state.compare_fail = [
            FailExpression.parse(text, "--pbs-compare-fail") for text in expressions
        ]

    @pytest.hookimpl
    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        payload = getattr(report, "pbs_cell", None)
        if payload is None or report.when != "call":
            return
        self.state.add(payload)
        self.progress.add(payload["records"])
        reporter = self.config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None and self.config.get_verbosity() >= 0 and self.progress.due():
            # xdist's controller prints dots without tracking the line, so start a fresh one
            reporter.ensure_newline()
            if self.config.pluginmanager.hasplugin("dsession"):
                reporter.write("\n")
            reporter.write_line(self.progress.line())

    @pytest.hookimpl
    def pytest_collection_finish(self, session: pytest.Session) -> None:
        self.progress.total_cells = sum(bool(_CELL_ITEM.search(i.nodeid)) for i in session.items)

    @pytest.hookimpl(optionalhook=True)
    def pytest_xdist_node_collection_finished(self, node: Any, ids: list[str]) -> None:
        # every worker collects the same items; count them once
        self.progress.total_cells = sum(bool(_CELL_ITEM.search(i)) for i in ids)

    @pytest.hookimpl
    def pytest_collectreport(self, report: pytest.CollectReport) -> None:
        if report.failed and _ERROR_PREFIX in str(report.longrepr):
            self.state.usage_errors.append(str(report.longrepr))

    # tryfirst: the verdicts must reach JUnit's test-suite properties before it writes the file
    @pytest.hookimpl(tryfirst=True)
    def pytest_sessionfinish(self, session: pytest.Session, exitstatus: int) -> None:
        config = self.config
        report_dir = _report_dir(config)
        command = "pytest " + " ".join(shlex.quote(a) for a in config.invocation_params.args)
        results = self.state.finish(report_dir, command)
        name = config.getoption("pbs_save")
        if results and (name is not None or config.getoption("pbs_autosave")):
            from pytest_pbs.store import RunStore

            saved = RunStore(Path(config.getoption("pbs_store"))).save(
                {r.evaluation.key: r.evaluation.report for r in results}, name or None
            )
            self.saved_id = saved.id
        self._junit_properties(results)
        if self.state.usage_errors:
            session.exitstatus = pytest.ExitCode.USAGE_ERROR
        elif any(not r.evaluation.verdict.passed for r in results) and session.exitstatus == 0:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED

    def _junit_properties(self, results: list[Any]) -> None:
        results = [r.evaluation for r in results]
        """Per pbs test: verdict, FR, scan p and every cell's LLR as JUnit suite properties."""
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
        from pytest_pbs.report.terminal import format_summary

        state = self.state
        if not state.results and not state.usage_errors:
            return
        terminalreporter.write_sep("=", "positional blind spots")
        for error in state.usage_errors:
            terminalreporter.write_line(error, red=True)
        for done in state.results:
            result = done.evaluation
            reproduce = f"pytest {shlex.quote(result.key)} --pbs-seed={result.settings.seed}"
            text = format_summary(
                result.key,
                result.analysis,
                result.verdict,
                reproduce,
                gate=result.report.get("baseline"),
                control=result.control,
            )
            for line in text.splitlines():
                terminalreporter.write_line(line)
            if result.stage_note:
                terminalreporter.write_line(f"  {result.stage_note}", yellow=True)
            for path in done.files:
                terminalreporter.write_line(f"  wrote {path}")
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
                "(exit code 1)",
                red=True,
                bold=True,
            )
        elif state.results:
            terminalreporter.write_line(
                f"pytest-pbs: {len(state.results)} pbs test(s) passed the gate", green=True
            )
