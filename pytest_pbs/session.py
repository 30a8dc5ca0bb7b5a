"""Controller side of a pbs session: gathers cell payloads, analyses each pbs test at the end.

Payloads arrive through the test reports (serialised across pytest-xdist), one per cell item;
a cell reported twice (a rerun) keeps its last payload, so nothing is doubled.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pytest_pbs.core.analysis import Analysis, analyze
from pytest_pbs.core.records import LogHeader, RolloutRecord, write_rollout_log
from pytest_pbs.core.regression import (
    BaselineGate,
    FailExpression,
    RunSummary,
    gate_against_baseline,
)
from pytest_pbs.core.search import get_strategy
from pytest_pbs.core.verdict import (
    Thresholds,
    Verdict,
    check_fr,
    check_region_llr,
    check_scan,
)
from pytest_pbs.core.workspace import Grid
from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.options import PbsSettings
from pytest_pbs.report.json_report import report_dict, write_report
from pytest_pbs.stages import completed_stages, stage_log_path


@dataclass(frozen=True)
class PbsTestResult:
    """The outcome of one pbs-marked test, after all its cells ran.

    Attributes
    ----------
    key : str
        Test id without the cell parameter.
    settings : PbsSettings
        Its resolved settings.
    analysis : Analysis
        The statistics.
    verdict : Verdict
        The gate's verdict (it also fails when cells are missing or nothing was recorded).
    missing_cells : tuple of (row, col)
        Cells whose item did not report (not run, setup error, interrupted).
    report : dict
        The report JSON (METHOD section 6 schema plus verdict, gate and control arm).
    gate : BaselineGate or None
        The comparison with a baseline or stored run, when one was given.
    control : dict or None
        Summary of the control arm (distractor removed), when it ran.
    files : tuple of Path
        Report files written.
    stage_note : str or None
        Set while a multi-stage search strategy has stages left (the run is not gated then).
    """

    key: str
    settings: PbsSettings
    analysis: Analysis
    verdict: Verdict
    missing_cells: tuple[tuple[int, int], ...]
    report: dict[str, Any] = field(default_factory=dict)
    gate: BaselineGate | None = None
    control: dict[str, Any] | None = None
    files: tuple[Path, ...] = ()
    stage_note: str | None = None

    @property
    def stem(self) -> str:
        """File stem of this test's report files."""
        return report_stem(self.key)


def report_stem(key: str) -> str:
    """File stem for a test id: ``dir/test_mod.py::test_fn[x]`` -> ``test_mod__test_fn_x``."""
    path, _, name = key.partition("::")
    module = Path(path).name.removesuffix(".py")
    stem = f"{module}__{name.replace('::', '__')}" if name else module
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).strip("_")


@dataclass
class PbsSession:
    """Payloads of every pbs test seen in this session, by test key.

    Attributes
    ----------
    run_seed : int
        The session's seed (markers may override it per test).
    payloads : dict
        ``key -> {(row, col): payload}`` of the distractor arm.
    control_payloads : dict
        The same for the control arm (distractor removed, same seeds).
    baselines : dict
        ``key -> (report dict, source)`` to gate against; key ``"*"`` applies to a lone test.
    compare_fail : list of FailExpression
        Thresholds on the change against the baseline.
    usage_errors : list of str
        pytest-pbs usage errors raised during collection (they make the exit code 4).
    n_demos : int
        Demonstrations the manifest asks for (``--pbs-demos``).
    warnings : list of str
        Problems that did not stop the run (e.g. no matplotlib for the HTML report).
    index : Path or None
        The index page, when several pbs tests wrote HTML reports.
    results : list of PbsTestResult
        Filled by :meth:`finish`.
    """

    run_seed: int
    payloads: dict[str, dict[tuple[int, int], dict[str, Any]]] = field(default_factory=dict)
    control_payloads: dict[str, dict[tuple[int, int], dict[str, Any]]] = field(default_factory=dict)
    baselines: dict[str, tuple[dict[str, Any], str]] = field(default_factory=dict)
    compare_fail: list[FailExpression] = field(default_factory=list)
    usage_errors: list[str] = field(default_factory=list)
    results: list[PbsTestResult] = field(default_factory=list)
    n_demos: int = 40
    warnings: list[str] = field(default_factory=list)
    index: Path | None = None

    def add(self, payload: dict[str, Any]) -> None:
        """Store one cell payload (the last one wins for a cell reported twice)."""
        store = self.control_payloads if payload.get("arm") == "control" else self.payloads
        cells = store.setdefault(payload["key"], {})
        cells[(int(payload["row"]), int(payload["col"]))] = payload

    def _baseline_for(self, key: str) -> tuple[dict[str, Any], str] | None:
        if key in self.baselines:
            return self.baselines[key]
        if "*" in self.baselines and len(self.payloads) == 1:
            return self.baselines["*"]
        return None

    def finish(self, report_dir: Path | None, command: str | None = None) -> list[PbsTestResult]:
        """Analyse every pbs test, apply the thresholds, write the reports."""
        self.results = []
        stems: set[str] = set()
        for key in sorted(self.payloads):
            result = self._finish_one(key, self.payloads[key], report_dir, stems, command)
            self.results.append(result)
        if report_dir is not None:
            self.index = self.write_index(report_dir)
        return self.results

    def _finish_one(
        self,
        key: str,
        cells: dict[tuple[int, int], dict[str, Any]],
        report_dir: Path | None,
        stems: set[str],
        command: str | None,
    ) -> PbsTestResult:
        first = cells[min(cells)]
        settings = PbsSettings.from_json(first["settings"])
        grid = Grid(settings.workspace, settings.grid)
        records: list[RolloutRecord] = []
        infeasible: list[tuple[int, int]] = []
        for cell in sorted(cells):
            payload = cells[cell]
            if not payload.get("feasible", True):
                infeasible.append(cell)
            records.extend(
                RolloutRecord.from_json(obj, f"{key} cell r{cell[0]}c{cell[1]}")
                for obj in payload["records"]
            )
        stage_note: str | None = None
        if settings.strategy != "uniform" and report_dir is not None:
            staged = self._staged(key, settings, cells, records, report_dir)
            if isinstance(staged, str):
                stage_note = staged
            else:
                records = staged
        records.sort(
            key=lambda r: (
                r.extra.get("stage", 0),
                r.cell or (-1, -1),
                r.k if r.k is not None else -1,
                r.x,
                r.y,
            )
        )
        started = time.perf_counter()
        analysis = analyze(
            records,
            grid,
            select=settings.select,
            max_window=settings.max_window,
            alpha=settings.alpha,
            permutations=settings.permutations,
            seed=settings.seed,
            infeasible_cells=infeasible,
        )
        thresholds = Thresholds(settings.alpha, settings.max_fr, settings.max_llr)
        missing = tuple(cell for cell in grid.cells() if cell not in cells)
        meta: dict[str, Any] = {
            "test": key,
            "settings": settings.to_json(),
            "missing_cells": [list(c) for c in missing],
            "reproduce": command,
        }
        meta.update(_scene_meta(cells))
        control = self._control_summary(key, grid)
        if control is not None:
            meta["control"] = control
        current = report_dict(analysis, meta=meta)

        reasons = [
            m
            for m in (
                check_fr(analysis, thresholds.max_fr),
                check_region_llr(analysis, thresholds.max_llr),
            )
            if m
        ]
        gate: BaselineGate | None = None
        baseline = self._baseline_for(key)
        if baseline is None:
            scan_reason = check_scan(analysis, thresholds.alpha)
            reasons = ([scan_reason] if scan_reason else []) + reasons
        else:
            report, source = baseline
            try:
                gate = gate_against_baseline(
                    RunSummary.from_report(current, "this run"),
                    RunSummary.from_report(report, source),
                    settings.alpha,
                )
            except PbsInputError as exc:
                self.usage_errors.append(f"pytest-pbs: {exc}")
                reasons.append(str(exc))
            else:
                reasons.extend(gate.reasons)
                reasons.extend(m for e in self.compare_fail if (m := e.fails(report, current)))
                current["baseline"] = _gate_json(gate, source)
        if missing:
            reasons.append(
                f"{len(missing)} of {grid.n_cells} cells did not report (not run, setup error or "
                "interrupted): the statistics cover only the cells that ran"
            )
        if not records:
            reasons.append("no rollout was recorded: call pbs_cell.record() in the test")
        if stage_note is not None:
            reasons = []  # an unfinished search is not gated
        verdict = Verdict(not reasons, tuple(reasons))
        current["verdict"] = {"passed": verdict.passed, "reasons": list(verdict.reasons)}

        files: list[Path] = []
        if report_dir is not None:
            stem = report_stem(key)
            while stem in stems:
                stem += "_"
            stems.add(stem)
            report_path = report_dir / f"{stem}.report.json"
            log_path = report_dir / f"{stem}.rollouts.jsonl"
            header_meta = {
                k: v
                for k, v in settings.to_json().items()
                if k not in ("workspace", "grid", "seed")
            }
            write_rollout_log(
                log_path,
                records,
                LogHeader(
                    settings.workspace, settings.grid, settings.seed, {"test": key, **header_meta}
                ),
            )
            files = [report_path, log_path]
            analysed = time.perf_counter()
            if stage_note is None:
                files.extend(
                    self._visual_reports(current, records, report_dir, stem, settings, log_path)
                )
            current["timings"] = {
                "analysis_s": round(analysed - started, 3),
                "visual_reports_s": round(time.perf_counter() - analysed, 3),
            }
            write_report(report_path, current)
            if stage_note is None and settings.strategy != "uniform":
                for stage in range(get_strategy(settings.strategy).n_stages - 1):
                    stage_log_path(report_dir, report_stem(key), stage).unlink(missing_ok=True)
        if stage_note is not None:
            current["stage_note"] = stage_note
        return PbsTestResult(
            key,
            settings,
            analysis,
            verdict,
            missing,
            current,
            gate,
            control,
            tuple(files),
            stage_note,
        )

    def _visual_reports(
        self,
        report: dict[str, Any],
        records: list[RolloutRecord],
        report_dir: Path,
        stem: str,
        settings: PbsSettings,
        log_path: Path,
    ) -> list[Path]:
        """HTML report, demo-collection manifest and placement guide (needs matplotlib)."""
        from pytest_pbs.report.html import write_html_report
        from pytest_pbs.report.manifest import (
            build_manifest,
            write_manifest,
            write_placement_guide,
        )

        scene = _scene_for(report.get("scene"))
        feasible = scene.is_feasible if scene is not None else None
        try:
            html = write_html_report(
                report,
                report_dir / f"{stem}.html",
                rollouts=records,
                scene=scene,
                title_meta={"policy": report.get("policy"), "scene": report.get("scene")},
                log_name=log_path.name,
            )
            manifest = build_manifest(
                report,
                scene_name=report.get("scene"),
                instruction=report.get("instruction"),
                policy=report.get("policy"),
                feasible=feasible,
                n_demos=self.n_demos,
                seed=settings.seed,
            )
            manifest_path = report_dir / f"{stem}.manifest.json"
            write_manifest(manifest, manifest_path)
            guide = write_placement_guide(manifest, scene, report_dir / f"{stem}.placement.png")
        except PbsMissingExtraError as exc:
            self.warnings.append(f"pytest-pbs: no HTML report or manifest: {exc}")
            return []
        finally:
            if scene is not None:
                scene.close()
        return [html, manifest_path, guide]

    def write_index(self, report_dir: Path) -> Path | None:
        """``index.html`` linking every pbs test's HTML report, when there are several."""
        pages = [
            (r.report, report_dir / f"{r.stem}.html")
            for r in self.results
            if (report_dir / f"{r.stem}.html").is_file()
        ]
        if len(pages) < 2:
            return None
        from pytest_pbs.report.html import write_index

        return write_index(pages, report_dir / "index.html")

    def _staged(
        self,
        key: str,
        settings: PbsSettings,
        cells: dict[tuple[int, int], dict[str, Any]],
        records: list[RolloutRecord],
        report_dir: Path,
    ) -> list[RolloutRecord] | str:
        """Keep an intermediate stage's rollouts (returns a note), or merge all stages."""
        n_stages = get_strategy(settings.strategy).n_stages
        stage = max(int(payload.get("stage", 0)) for payload in cells.values())
        stem = report_stem(key)
        if stage < n_stages - 1:
            header_meta = {
                k: v
                for k, v in settings.to_json().items()
                if k not in ("workspace", "grid", "seed")
            }
            path = stage_log_path(report_dir, stem, stage)
            write_rollout_log(
                path,
                records,
                LogHeader(
                    settings.workspace,
                    settings.grid,
                    settings.seed,
                    {"test": key, "stage": stage, **header_meta},
                ),
            )
            return (
                f"stage {stage + 1} of {n_stages} of strategy {settings.strategy!r} done "
                f"({len(records)} rollouts kept in {path}); run the same command again for "
                f"stage {stage + 2}"
            )
        return completed_stages(report_dir, stem, settings) + records

    def _control_summary(self, key: str, grid: Grid) -> dict[str, Any] | None:
        """Failure rates of the control arm (distractor removed), overall and per cell."""
        cells = self.control_payloads.get(key)
        if not cells:
            return None
        n = [[0] * grid.n for _ in range(grid.n)]
        failures = [[0] * grid.n for _ in range(grid.n)]
        errors = 0
        for (row, col), payload in cells.items():
            for obj in payload["records"]:
                if obj.get("error") is not None:
                    errors += 1
                    continue
                n[row][col] += 1
                failures[row][col] += int(bool(obj["failed"]))
        total_n = sum(map(sum, n))
        total_f = sum(map(sum, failures))
        return {
            "n_rollouts": total_n,
            "failures": total_f,
            "n_errors": errors,
            "fr": total_f / total_n if total_n else None,
            "cells_n": n,
            "cells_failures": failures,
        }


def _gate_json(gate: BaselineGate, source: str) -> dict[str, Any]:
    """The report's ``baseline`` section: each region marked new / known / rise / gone."""
    return {
        "source": source,
        "passed": gate.passed,
        "regions": [
            {
                "cells": [list(c) for c in r.cells],
                "bounds": list(r.bounds),
                "status": r.status,
                "p_value": r.p_value,
            }
            for r in gate.regions
        ],
    }


def _scene_meta(cells: dict[tuple[int, int], dict[str, Any]]) -> dict[str, Any]:
    """``scene`` / ``policy`` labels that tests attached to their cells, if any."""
    meta: dict[str, Any] = {}
    for payload in cells.values():
        for field_name in ("scene", "policy", "instruction"):
            value = payload.get("labels", {}).get(field_name)
            if value is not None and field_name not in meta:
                meta[field_name] = value
    return meta


def _scene_for(name: object) -> Any:
    """The scene a test labelled its cells with (``pbs_cell.label(scene=...)``), for the top
    view and feasibility of the reports; None when unlabelled or not loadable here."""
    if not isinstance(name, str) or not name:
        return None
    from pytest_pbs.sim import load_scene

    try:
        return load_scene(name)
    except (PbsInputError, PbsMissingExtraError, OSError):
        return None
