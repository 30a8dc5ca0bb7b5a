"""The controller: the process that sees every report (the only one without xdist, else the
xdist controller). It gathers the cells' payloads, decides early-stop stages, turns a crashed
worker's cell into error outcomes, and at the session end evaluates, writes and prints."""

from __future__ import annotations

import shlex
import threading
from pathlib import Path

import pytest

from pytest_pbs.core.payload import CellPayload
from pytest_pbs.errors import PbsInputError
from pytest_pbs.plugin.config import ERROR_PREFIX
from pytest_pbs.plugin.items import cell_items, early_stop_cells, parse_item_id
from pytest_pbs.plugin.state import PbsState
from pytest_pbs.plugin.xdist import release_xdist_workers, warm_up_session_end
from pytest_pbs.report.progress import Progress
from pytest_pbs.results.session import PbsSession, PbsTestResult, SessionSettings

__all__ = ["Controller"]


class Controller:
    """Hooks of the controller, registered only there (``pbs-controller``)."""

    def __init__(self, config: pytest.Config, state: PbsState) -> None:
        self.config = config
        self.state = state
        self.session = PbsSession(_session_settings(state))
        self.saved_id: str | None = None
        self.exit_code = 0
        self.progress = Progress()
        self._warm_up: threading.Thread | None = None
        #: Usage errors said once (by the cell-independent form of their message).
        self._said: set[str] = set()
        #: Collection errors of pytest-pbs: pytest prints them; they make the exit code 4.
        self.collection_errors: list[str] = []
        options = state.config.options
        if options.resume and state.config.report_dir is not None:
            from pytest_pbs.plugin.resume import resume_note

            self.session.warnings.append(resume_note(state.config.report_dir))

    @pytest.hookimpl
    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        error = getattr(report, "pbs_usage_error", None)
        if error and getattr(report, "pbs_usage_key", error) not in self._said:
            self._said.add(getattr(report, "pbs_usage_key", error))
            self.session.usage_errors.append(error)
        payload = getattr(report, "pbs_cell", None)
        if payload is None or report.when != "call":
            if report.when == "setup" and not report.passed:
                self._early_mark(report.nodeid)
            return
        self._add(payload)
        reporter = self.config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None and self.config.get_verbosity() >= 0 and self.progress.due():
            # xdist's controller prints dots without tracking the line, so start a fresh one
            reporter.ensure_newline()
            if self.config.pluginmanager.hasplugin("dsession"):
                reporter.write("\n")
            reporter.write_line(self.progress.line())

    def _add(self, payload: CellPayload) -> None:
        self.session.add(payload)
        self.progress.add(payload["records"])
        if payload.get("early_stage"):
            self._early_advance(payload["key"])

    def _early_mark(self, nodeid: str) -> bool:
        """An early-stop stage item ended without a payload: count it as reported."""
        item = parse_item_id(nodeid)
        if item is None or not item.param.stage:
            return False
        param = item.param
        self.session.mark_early(item.key, param.stage, (param.row, param.col))
        self._early_advance(item.key)
        return True

    def _early_advance(self, key: str) -> None:
        """Decide the stages of ``key`` that are complete and publish the decisions."""
        from pytest_pbs.results.early_stop import DecisionBoard

        tracker = self.session.early.get(key)
        if tracker is None:
            return
        try:
            changed = tracker.advance()
        except Exception as exc:  # the run goes on at full budget; the error is reported
            self.session.warnings.append(
                f"pytest-pbs: the early-stop decision of {key} failed ({type(exc).__name__}: "
                f"{exc}); the remaining stages run"
            )
            return
        if changed:
            board = DecisionBoard(Path(self.state.config.early_dir))
            board.publish(key, len(tracker.looks), tracker.stopped_at)

    @pytest.hookimpl(optionalhook=True)
    def pytest_handlecrashitem(self, crashitem: str, report: object, sched: object) -> None:
        """xdist lost a worker while it ran ``crashitem``: that cell's unfinished rollouts
        become "worker crashed" error outcomes, its finished ones come from the journal."""
        from pytest_pbs.plugin.crash import crashed_cell

        if self._early_mark(crashitem):
            self.session.warnings.append(
                f"pytest-pbs: a worker crashed in {crashitem}; that stage's cell is reported "
                "missing"
            )
            return
        item = parse_item_id(crashitem)
        if item is None:
            return
        payload, warning = crashed_cell(self.state.journal, self.session, item, crashitem, report)
        if warning:
            self.session.warnings.append(warning)
        if payload is not None:
            self.session.add(payload)
            self.progress.add(payload["records"])

    @pytest.hookimpl
    def pytest_collection_finish(self, session: pytest.Session) -> None:
        self._collected([item.nodeid for item in session.items])

    @pytest.hookimpl(optionalhook=True)
    def pytest_xdist_node_collection_finished(self, node: object, ids: list[str]) -> None:
        # every worker collects the same items; count them once
        self._collected(ids)
        if self.progress.total_cells and self._warm_up is None:
            # the workers run the rollouts: meanwhile the idle controller imports what its
            # session end (the one part of the run no worker shares) would import first
            self._warm_up = warm_up_session_end(self.state.config.report_dir is not None)

    def _collected(self, nodeids: list[str]) -> None:
        """What the run will report: the cells to count, the early-stop cells to expect."""
        self.progress.total_cells = cell_items(nodeids)
        self.session.collected_early(early_stop_cells(nodeids))

    @pytest.hookimpl
    def pytest_collectreport(self, report: pytest.CollectReport) -> None:
        if report.failed and ERROR_PREFIX in str(report.longrepr):
            self.collection_errors.append(str(report.longrepr))

    # tryfirst: the verdicts must reach JUnit's test-suite properties before it writes the file
    @pytest.hookimpl(tryfirst=True)
    def pytest_sessionfinish(self, session: pytest.Session, exitstatus: int) -> None:
        from pytest_pbs.plugin.output import add_junit_properties

        results = self._finish()
        self._save(results)
        add_junit_properties(self.config, results)
        if self.session.usage_errors or self.collection_errors:
            session.exitstatus = pytest.ExitCode.USAGE_ERROR
        elif session.exitstatus == 0 and (
            self.session.write_errors or any(not r.evaluation.verdict.passed for r in results)
        ):
            session.exitstatus = pytest.ExitCode.TESTS_FAILED
        self.exit_code = int(session.exitstatus)

    def _finish(self) -> list[PbsTestResult]:
        """Evaluate and write every pbs test while xdist's workers exit."""
        # every worker is done: they exit while the reports below are written
        releasing = release_xdist_workers(self.config) if self.progress.total_cells else None
        if self._warm_up is not None:
            self._warm_up.join(timeout=60)
        args = self.config.invocation_params.args
        command = "pytest " + " ".join(shlex.quote(a) for a in args)
        try:
            return self.session.finish(self.state.config.report_dir, command)
        finally:
            if releasing is not None:  # before xdist's own teardown runs
                releasing.join()

    def _save(self, results: list[PbsTestResult]) -> None:
        """``--pbs-save`` / ``--pbs-autosave``: this run's reports into the store."""
        options = self.state.config.options
        if not results or (options.save is None and not options.autosave):
            return
        from pytest_pbs.results.store import RunStore

        reports = {r.evaluation.key: r.evaluation.report for r in results}
        try:
            saved = RunStore(Path(options.store)).save(reports, options.save or None)
        except OSError as exc:
            self.session.write_errors.append(f"pytest-pbs: cannot save this run ({exc})")
        else:
            self.saved_id = saved.id

    @pytest.hookimpl
    def pytest_terminal_summary(self, terminalreporter: pytest.TerminalReporter) -> None:
        from pytest_pbs.plugin.output import write_summary

        write_summary(terminalreporter, self.config, self.session, self.saved_id)

    def write_gate_line(self) -> None:
        """The session's gate verdict, as the last line of the terminal output."""
        from pytest_pbs.plugin.output import gate_line

        reporter = self.config.pluginmanager.get_plugin("terminalreporter")
        gate = gate_line(self.session, self.exit_code)
        if reporter is not None and gate is not None:
            text, failed = gate
            markup = {"red": True, "bold": True} if failed else {"green": True}
            reporter.write_sep("=", text, **markup)


def _session_settings(state: PbsState) -> SessionSettings:
    """The baselines and limits of the session end, read once (a usage error if invalid)."""
    from pytest_pbs.core.regression import FailExpression
    from pytest_pbs.plugin.baselines import load_baselines

    options = state.config.options
    try:
        baselines = load_baselines(state)
        compare_fail = tuple(
            FailExpression.parse(text, "--pbs-compare-fail") for text in options.compare_fail
        )
    except PbsInputError as exc:
        raise pytest.UsageError(f"{ERROR_PREFIX} {exc}") from None
    return SessionSettings(
        baselines, compare_fail, options.demos, options.max_error_rate, options.baseline_strict
    )
