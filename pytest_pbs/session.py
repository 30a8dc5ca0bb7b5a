"""Controller side of a pbs session: gathers cell payloads, analyses each pbs test at the end.

Payloads arrive through the test reports (serialised across pytest-xdist), one per cell item;
a cell reported twice (a rerun) keeps its last payload, so nothing is doubled.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pytest_pbs.core.analysis import Analysis, analyze
from pytest_pbs.core.records import LogHeader, RolloutRecord, write_rollout_log
from pytest_pbs.core.verdict import Thresholds, Verdict, evaluate
from pytest_pbs.core.workspace import Grid
from pytest_pbs.options import PbsSettings
from pytest_pbs.report.json_report import report_dict, write_report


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
    files : tuple of Path
        Report files written.
    """

    key: str
    settings: PbsSettings
    analysis: Analysis
    verdict: Verdict
    missing_cells: tuple[tuple[int, int], ...]
    files: tuple[Path, ...] = ()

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
        ``key -> {(row, col): payload}``.
    usage_errors : list of str
        pytest-pbs usage errors raised during collection (they make the exit code 4).
    results : list of PbsTestResult
        Filled by :meth:`finish`.
    """

    run_seed: int
    payloads: dict[str, dict[tuple[int, int], dict[str, Any]]] = field(default_factory=dict)
    usage_errors: list[str] = field(default_factory=list)
    results: list[PbsTestResult] = field(default_factory=list)

    def add(self, payload: dict[str, Any]) -> None:
        """Store one cell payload (the last one wins for a cell reported twice)."""
        cells = self.payloads.setdefault(payload["key"], {})
        cells[(int(payload["row"]), int(payload["col"]))] = payload

    def finish(self, report_dir: Path | None, command: str | None = None) -> list[PbsTestResult]:
        """Analyse every pbs test, apply the thresholds, write the reports."""
        self.results = []
        stems: set[str] = set()
        for key in sorted(self.payloads):
            result = self._finish_one(key, self.payloads[key], report_dir, stems, command)
            self.results.append(result)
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
        records.sort(key=lambda r: (r.cell or (-1, -1), r.k if r.k is not None else -1, r.x, r.y))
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
        verdict = evaluate(analysis, Thresholds(settings.alpha, settings.max_fr, settings.max_llr))
        missing = tuple(cell for cell in grid.cells() if cell not in cells)
        extra_reasons = []
        if missing:
            extra_reasons.append(
                f"{len(missing)} of {grid.n_cells} cells did not report (not run, setup error or "
                "interrupted): the statistics cover only the cells that ran"
            )
        if not records:
            extra_reasons.append("no rollout was recorded: call pbs_cell.record() in the test")
        if extra_reasons:
            verdict = Verdict(False, verdict.reasons + tuple(extra_reasons))

        files: list[Path] = []
        if report_dir is not None:
            stem = report_stem(key)
            while stem in stems:
                stem += "_"
            stems.add(stem)
            meta = {
                "test": key,
                "settings": settings.to_json(),
                "missing_cells": [list(c) for c in missing],
                "reproduce": command,
            }
            report_path = report_dir / f"{stem}.report.json"
            log_path = report_dir / f"{stem}.rollouts.jsonl"
            write_report(report_path, report_dict(analysis, verdict=verdict, meta=meta))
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
        return PbsTestResult(key, settings, analysis, verdict, missing, tuple(files))
