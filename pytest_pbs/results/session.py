"""Controller side of a pbs session: gathers cell payloads, evaluates and emits each pbs test.

Payloads arrive through the test reports (serialised across pytest-xdist), one per cell item;
a cell reported twice (a rerun) keeps its last payload, so nothing is doubled. At session end
each test is evaluated (:func:`pytest_pbs.results.evaluation.evaluate`, pure) and its files
written (:func:`pytest_pbs.results.emit.emit`); reading earlier stages and removing their logs
is the only other I/O here.

What the session end is told before the first payload arrives (the baselines, the error
limit, the manifest's demos) is a frozen :class:`SessionSettings`, apart from what it gathers
and finds (:class:`PbsSession`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pytest_pbs.core.defaults import DEFAULT_DEMOS
from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.factors import Level
from pytest_pbs.core.payload import CellPayload, control_ignored_warning
from pytest_pbs.core.regression import FailExpression
from pytest_pbs.core.verdict import Verdict
from pytest_pbs.errors import PbsMissingExtraError
from pytest_pbs.options import DEFAULT_MAX_ERROR_RATE, PbsSettings
from pytest_pbs.report.json_report import verdict_json
from pytest_pbs.results.emit import emit, report_stem
from pytest_pbs.results.evaluation import Baseline, CellPayloads, Evaluation, evaluate, stage_of
from pytest_pbs.results.stages import completed_stages, stage_log_path

if TYPE_CHECKING:  # pragma: no cover
    from pytest_pbs.results.early_stop import EarlyStopTracker

__all__ = [
    "FactorResult",
    "PbsSession",
    "PbsTestResult",
    "SessionSettings",
    "report_stem",
]

Cell = tuple[int, int]


@dataclass(frozen=True)
class PbsTestResult:
    """One pbs test after the session: its evaluation and the files written for it.

    Attributes
    ----------
    evaluation : Evaluation
        Statistics, gate, verdict and report.
    files : tuple of Path
        Report files written (empty without ``--pbs-report``).
    stem : str
        File stem of its report files.
    """

    evaluation: Evaluation
    files: tuple[Path, ...] = ()
    stem: str = ""


@dataclass(frozen=True)
class SessionSettings:
    """What the session end is told before the first payload arrives (fixed for the run).

    Attributes
    ----------
    baselines : dict
        ``key -> Baseline`` to gate against; key ``"*"`` applies to a lone test.
    compare_fail : tuple of FailExpression
        Thresholds on the change against the baseline.
    n_demos : int
        Demonstrations the manifest asks for (``--pbs-demos``).
    max_error_rate : float or None
        ``--pbs-max-error-rate``: more errored rollouts than this share fail a test.
    strict_baseline : bool
        ``--pbs-baseline-strict``: a test the baselines have no entry for fails (else it is
        judged by its own scan, and said to be not gated).
    """

    baselines: Mapping[str, Baseline] = field(default_factory=dict)
    compare_fail: tuple[FailExpression, ...] = ()
    n_demos: int = DEFAULT_DEMOS
    max_error_rate: float | None = DEFAULT_MAX_ERROR_RATE
    strict_baseline: bool = False


@dataclass
class PbsSession:
    """Payloads of every pbs test seen in this session, by test key, and what became of them.

    Attributes
    ----------
    settings : SessionSettings
        The baselines, thresholds and limits (fixed for the run).
    payloads : dict
        ``key -> {(row, col): payload}`` of the distractor arm.
    control_payloads : dict
        The same for the control arm (distractor removed, same seeds).
    usage_errors : list of str
        pytest-pbs usage errors (they make the exit code 4).
    warnings : list of str
        Problems that did not stop the run (e.g. no matplotlib for the HTML report).
    index : Path or None
        The index page, when several pbs tests wrote HTML reports.
    early : dict
        ``key -> EarlyStopTracker`` of the tests run with ``--pbs-early-stop``.
    results : list of PbsTestResult
        Filled by :meth:`finish`.
    write_errors : list of str
        Tests whose evaluation or files failed (each isolated from the others; they fail the
        session).
    factor_results : list of FactorResult
        Filled by :meth:`finish` for every test with ``factors=`` (one per test, across its
        level combinations).
    """

    settings: SessionSettings = field(default_factory=SessionSettings)
    payloads: dict[str, dict[Cell, CellPayload]] = field(default_factory=dict)
    control_payloads: dict[str, dict[Cell, CellPayload]] = field(default_factory=dict)
    usage_errors: list[str] = field(default_factory=list)
    results: list[PbsTestResult] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    index: Path | None = None
    write_errors: list[str] = field(default_factory=list)
    early: dict[str, EarlyStopTracker] = field(default_factory=dict)
    _early_marks: dict[str, list[tuple[int, Cell]]] = field(default_factory=dict)
    _early_collected: dict[str, dict[int, set[Cell]]] = field(default_factory=dict)
    _early_baselines: dict[str, Baseline] = field(default_factory=dict)
    factor_results: list[FactorResult] = field(default_factory=list)

    def add(self, payload: CellPayload) -> None:
        """Store one cell payload (the last one wins for a cell reported twice)."""
        if payload.get("early_stage"):
            key = payload["key"]
            if key not in self.early:
                # imported here: its sequential design needs scipy.stats (0.4 s per process)
                from pytest_pbs.results.early_stop import EarlyStopTracker

                tracker = EarlyStopTracker(key, PbsSettings.from_json(payload["settings"]))
                baseline = self._baseline_for(key, early=True)
                if baseline is not None:
                    tracker.against(baseline.report, baseline.source)
                    self._early_baselines[key] = baseline
                for stage, cell in self._early_marks.pop(key, []):
                    tracker.mark(stage, cell)
                self._mark_not_collected(tracker)
                self.early[key] = tracker
            self.early[key].add(payload)
            return
        store = self.control_payloads if payload.get("arm") == "control" else self.payloads
        cells = store.setdefault(payload["key"], {})
        cells[(int(payload["row"]), int(payload["col"]))] = payload

    def collected_early(self, items: Mapping[str, Mapping[int, set[Cell]]]) -> None:
        """The early-stop items this run collected: ``key -> {stage: cells}``.

        A cell left out of a stage (deselected with ``-k``, say) never reports: it counts as
        reported missing, so that the stage can still be decided.
        """
        self._early_collected = {key: dict(stages) for key, stages in items.items()}

    def _mark_not_collected(self, tracker: EarlyStopTracker) -> None:
        from pytest_pbs.results.early_stop import design_of

        collected = self._early_collected.get(tracker.key)
        if collected is None:
            return
        n = tracker.settings.grid
        for stage in range(1, len(design_of(tracker.settings).bounds) + 1):
            for cell in [(r, c) for r in range(n) for c in range(n)]:
                if cell not in collected.get(stage, ()):
                    tracker.mark(stage, cell)

    def mark_early(self, key: str, stage: int, cell: Cell) -> None:
        """An early-stop stage item of ``key`` ended without a payload (setup error, skip)."""
        if key in self.early:
            self.early[key].mark(stage, cell)
        else:
            self._early_marks.setdefault(key, []).append((stage, cell))

    def _baseline_for(self, key: str, early: bool = False) -> Baseline | None:
        baselines = self.settings.baselines
        if key in baselines:
            return baselines[key]
        # "*" gates a lone test; an early-stop test's first payload may come before the others
        tests = set(self.payloads) | set(self.early) | {key}
        if "*" in baselines and (len(tests) == 1 or early):
            return baselines["*"]
        return None

    def finish(self, report_dir: Path | None, command: str | None = None) -> list[PbsTestResult]:
        """Evaluate every pbs test, then write its files when ``report_dir`` is set."""
        self.results = []
        stems: set[str] = set()
        for key in sorted(set(self.payloads) | set(self.early)):
            tracker = self.early.get(key)
            if tracker is not None:
                payloads = CellPayloads(key, tracker.merged())
            else:
                payloads = CellPayloads(key, self.payloads[key], self.control_payloads.get(key, {}))
            stem = report_stem(key)
            while stem in stems:
                stem += "_"
            stems.add(stem)
            try:
                result, files = self._finish_test(payloads, report_dir, stem, command)
            except OSError as exc:
                self.write_errors.append(_write_error(report_dir, key, exc))
                continue
            except Exception as exc:  # one test's failure must not take the others with it
                self.write_errors.append(
                    f"pytest-pbs: evaluating {key} failed ({type(exc).__name__}: {exc})"
                )
                continue
            self.results.append(PbsTestResult(result, files, stem))
        self._finish_factors(report_dir)
        if report_dir is not None:
            try:
                self.index = self.write_index(report_dir)
            except OSError as exc:
                self.write_errors.append(f"pytest-pbs: cannot write the index page ({exc})")
        return self.results

    def _finish_test(
        self, payloads: CellPayloads, report_dir: Path | None, stem: str, command: str | None
    ) -> tuple[Evaluation, tuple[Path, ...]]:
        earlier = []
        stage, n_stages = stage_of(payloads)
        if report_dir is not None and n_stages > 1 and stage == n_stages - 1:
            earlier = completed_stages(report_dir, stem, payloads.settings)
        tracker = self.early.get(payloads.key)
        baseline = self._early_baselines.get(payloads.key) or self._baseline_for(payloads.key)
        result = evaluate(
            payloads,
            early_stop=None if tracker is None else tracker.summary(),
            baseline=baseline,
            compare_fail=self.settings.compare_fail,
            earlier_stages=earlier,
            n_demos=self.settings.n_demos,
            command=command,
            max_error_rate=self.settings.max_error_rate,
        )
        if baseline is None and self.settings.baselines and result.stage_note is None:
            result = self._not_gated(result)
        self.usage_errors.extend(result.usage_errors)
        ignored = control_ignored_warning(payloads.key, payloads.cells, payloads.control)
        if ignored:
            self.warnings.append(ignored)
        files: tuple[Path, ...] = ()
        if report_dir is not None:
            emitted = emit(result, report_dir, stem)
            files = emitted.files
            self.warnings.extend(emitted.warnings)
            if result.finished and n_stages > 1:
                for done in range(n_stages - 1):
                    stage_log_path(report_dir, stem, done).unlink(missing_ok=True)
        return result, files

    def _not_gated(self, result: Evaluation) -> Evaluation:
        """A test the baselines have no entry for: said so in the report and the summary, and
        failed under ``--pbs-baseline-strict``."""
        note = "not gated: no baseline entry"
        report: ReportJson = {**result.report, "not_gated": "no baseline entry"}
        if not self.settings.strict_baseline:
            self.warnings.append(
                f"pytest-pbs: {result.key} is {note} (its verdict is its own scan's); "
                "--pbs-baseline-strict fails such a test"
            )
            return replace(result, report=report)
        verdict = Verdict(False, (*result.verdict.reasons, f"{note} (--pbs-baseline-strict)"))
        report["verdict"] = verdict_json(result.analysis, verdict)
        return replace(result, verdict=verdict, report=report)

    def _finish_factors(self, report_dir: Path | None) -> None:
        """Per test with factors: the statistics across its level combinations and their files."""
        self.factor_results = []
        groups: dict[str, list[tuple[PbsTestResult, dict[str, Level]]]] = {}
        for result in self.results:
            found = _levels_of(self.payloads.get(result.evaluation.key, {}))
            if found is not None:
                levels, group = found
                groups.setdefault(group, []).append((result, levels))
        for group, members in sorted(groups.items()):
            try:
                self.factor_results.append(_factor_result(group, members, report_dir))
            except OSError as exc:
                self.write_errors.append(_write_error(report_dir, group, exc))
            except Exception as exc:  # one test's failure must not take the others with it
                self.write_errors.append(
                    f"pytest-pbs: the factor analysis of {group} failed "
                    f"({type(exc).__name__}: {exc})"
                )

    def write_index(self, report_dir: Path) -> Path | None:
        """``index.html`` linking every pbs test's HTML report, when there are several."""
        pages: list[tuple[Mapping[str, object], Path]] = [
            (r.evaluation.report, report_dir / f"{r.stem}.html")
            for r in self.results
            if (report_dir / f"{r.stem}.html").is_file()
        ]
        for factor in self.factor_results:  # each test with factors= links its factors page
            page = next((f for f in factor.files if f.name.endswith(".factors.html")), None)
            if page is not None:
                doc = factor.document
                depends = ", ".join(doc["depends_on"]) or "none"
                runs = sum(int(c["n_rollouts"]) for c in doc["combinations"])
                pages.append(
                    (
                        {
                            "test": f"{factor.group}: factors (depends on {depends})",
                            "n_rollouts": runs,
                        },
                        page,
                    )
                )
        if len(pages) < 2:
            return None
        from pytest_pbs.report.index_page import write_index

        return write_index(pages, report_dir / "index.html")


@dataclass(frozen=True)
class FactorResult:
    """One test with factors after the session.

    Attributes
    ----------
    group : str
        The test key without the level part.
    document : dict
        The factors JSON (:func:`pytest_pbs.report.factors.factors_dict`).
    files : tuple of Path
        ``<stem>.factors.json`` and ``.factors.html`` when written.
    warnings : tuple of str
        Problems that did not stop it (e.g. no matplotlib for the page).
    """

    group: str
    document: dict[str, Any]
    files: tuple[Path, ...] = ()
    warnings: tuple[str, ...] = ()


def _levels_of(cells: Mapping[Cell, CellPayload]) -> tuple[dict[str, Level], str] | None:
    """``(levels, factor group)`` of a test's payloads, None for a test without factors."""
    for payload in cells.values():
        if "levels" in payload and "factor_group" in payload:
            return dict(payload["levels"]), str(payload["factor_group"])
    return None


def _factor_result(
    group: str,
    members: Sequence[tuple[PbsTestResult, dict[str, Level]]],
    report_dir: Path | None,
) -> FactorResult:
    """Analyse one test's level combinations together and write its factors files."""
    from pytest_pbs.core.factor_analysis import LevelRun, analyze_factors
    from pytest_pbs.core.files import validate_document, write_json_document
    from pytest_pbs.core.workspace import Grid
    from pytest_pbs.report.factors import factors_dict, write_factors_html

    settings = members[0][0].evaluation.settings
    from pytest_pbs.core.factors import level_indices

    # in the marker's level order, not the keys' alphabetical one
    members = sorted(members, key=lambda m: level_indices(settings.factors, m[1]))
    runs = [LevelRun(levels, r.evaluation.records, r.evaluation.key) for r, levels in members]
    analysis = analyze_factors(
        runs,
        settings.factors,
        Grid(settings.require_workspace(), settings.grid),
        alpha=settings.alpha,
        permutations=settings.permutations,
        seed=settings.seed,
        select=settings.select,
        max_window=settings.max_window,
        analyses={r.evaluation.key: r.evaluation.analysis for r, _ in members},
    )
    combinations = []
    for result, levels in members:
        ev = result.evaluation
        entry: dict[str, object] = {
            "levels": levels,
            "key": ev.key,
            "n_rollouts": ev.analysis.n_rollouts,
            "fr": ev.report.get("fr"),
            "scan_p": ev.report.get("scan_p"),
            "passed": ev.verdict.passed,
        }
        for suffix, name in (
            (".report.json", "report"),
            (".manifest.json", "manifest"),
            (".html", "html"),
        ):
            if report_dir is not None and (report_dir / f"{result.stem}{suffix}").is_file():
                entry[name] = f"{result.stem}{suffix}"
        combinations.append(entry)
    doc = factors_dict(analysis, test=group, combinations=combinations, settings=settings.to_json())
    validate_document(doc, "factors", f"factors JSON of {group}")
    files: list[Path] = []
    warnings: list[str] = []
    if report_dir is not None:
        stem = report_stem(group)
        files.append(write_json_document(report_dir / f"{stem}.factors.json", doc))
        try:
            files.append(write_factors_html(doc, report_dir / f"{stem}.factors.html"))
        except PbsMissingExtraError as exc:
            warnings.append(f"pytest-pbs: no factors page: {exc}")
    return FactorResult(group, doc, tuple(files), tuple(warnings))


def _write_error(report_dir: Path | None, key: str, exc: OSError) -> str:
    return (
        f"pytest-pbs: cannot write the reports of {key} into {report_dir} "
        f"({type(exc).__name__}: {exc.strerror or exc}); the rollout journal written so far is "
        "intact: free space or make the directory writable, then rerun the same command with "
        "--pbs-resume (no finished rollout runs again)"
    )
