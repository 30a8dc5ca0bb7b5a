"""The report JSON (``schemas/report.schema.json``), written by ``analyze``, ``simulate`` and the
plugin, and read back by ``report``, ``compare`` and ``--pbs-baseline``."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, cast

from pytest_pbs.core.analysis import Analysis, CellStats, Region
from pytest_pbs.core.documents import CellJson, RegionJson, ReportJson, ReportMetaJson
from pytest_pbs.core.files import VERSIONS, read_json_document, write_json_document
from pytest_pbs.core.verdict import Verdict, verdict_label
from pytest_pbs.errors import PbsInputError

if TYPE_CHECKING:  # pragma: no cover
    from pytest_pbs.core.stats.power import PowerFigures
    from pytest_pbs.core.stats.selection import ScanResult

REPORT_VERSION = VERSIONS["report"]


def _round(value: float | None) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return float(value)


def report_dict(
    analysis: Analysis,
    *,
    verdict: Verdict | None = None,
    meta: ReportMetaJson | None = None,
) -> ReportJson:
    """The report of one run as a JSON-serialisable dict.

    Top-level keys ``grid``, ``workspace``, ``n_rollouts``, ``fr``, ``morans_i``,
    ``region_llr``, ``scan_p``, ``max_window``, ``selection``, ``cells`` and ``regions`` are the
    stable contract (``docs/method.md``); the rest extends it.

    Parameters
    ----------
    analysis
        The statistics.
    verdict
        The threshold verdict, when the run was gated.
    meta
        Extra top-level fields (test id, settings, scene, policy, ...).
    """
    scan = analysis.scan
    report: ReportJson = {
        "version": REPORT_VERSION,
        "grid": analysis.grid.n,
        "workspace": list(analysis.grid.workspace.as_tuple()),
        "n_rollouts": analysis.n_rollouts,
        "failures": analysis.failures,
        "n_errors": analysis.n_errors,
        "fr": _round(analysis.fr),
        "morans_i": _round(analysis.morans_i),
        "morans_p": _round(analysis.morans_p),
        "morans_p_clustering": _round(analysis.morans_p_clustering),
        "region_llr": float(analysis.region_llr),
        "scan_p": None if scan is None else float(scan.p_value),
        "max_window": scan.max_window if scan is not None else None,
        "selection": str(analysis.selection),
        "seed": analysis.seed,
        "note": analysis.note,
        "scan": None if scan is None else _scan_json(scan),
        "cells": [_cell_json(c) for c in analysis.cells],
        "regions": [_region_json(r) for r in analysis.regions],
        "power": None if analysis.power is None else _power_json(analysis.power),
    }
    if verdict is not None:
        report["verdict"] = verdict_json(analysis, verdict)
    if meta:
        report = {**report, **meta}
    return report


def _scan_json(scan: ScanResult) -> dict[str, object]:
    """The report's ``scan``: the scan's p-value, critical LLR and accepted windows."""
    return {
        "p_value": scan.p_value,
        "max_llr": scan.max_llr,
        "critical_llr": _round(scan.critical_llr),
        "alpha": scan.alpha,
        "permutations": scan.permutations,
        "max_window": scan.max_window,
        "windows": [
            {
                "row": w.row,
                "col": w.col,
                "height": w.height,
                "width": w.width,
                "llr": w.llr,
                "p_value": w.p_value,
            }
            for w in scan.accepted
        ],
    }


def _cell_json(c: CellStats) -> CellJson:
    """One entry of the report's ``cells``."""
    cell: CellJson = {
        "row": c.row,
        "col": c.col,
        "bounds": list(c.bounds),
        "n": c.n,
        "failures": c.failures,
        "n_errors": c.n_errors,
        "fr": c.fr,
        "wilson": None if c.wilson is None else list(c.wilson),
        "llr": c.llr,
        "selected": c.selected,
        "region": c.region,
        "feasible": c.feasible,
    }
    if c.outcomes:
        cell["outcomes"] = [[seed, int(f)] for seed, f in c.outcomes]
    return cell


def _region_json(r: Region) -> RegionJson:
    """One entry of the report's ``regions``."""
    return {
        "id": r.id,
        "cells": [[row, col] for row, col in r.cells],
        "bounds": list(r.bounds),
        "llr": r.llr,
        "p_in": r.p_in,
        "p_out": r.p_out,
        "n_in": r.n_in,
        "failures_in": r.failures_in,
    }


def _power_json(power: PowerFigures) -> dict[str, object]:
    """The report's ``power``: what the run could have seen, and whether it is conclusive."""
    return {
        "fr": power.fr,
        "rollouts_per_cell": power.rollouts_per_cell,
        "power": power.power,
        "critical_llr": _round(power.critical_llr),
        "detectable_rise_1cell": power.rise_1cell,
        "detectable_rise_2x2": power.rise_2x2,
        "status": power.status,
        "reason": power.reason,
    }


def verdict_json(analysis: Analysis, verdict: Verdict) -> dict[str, object]:
    """The report's ``verdict``: ``passed``, ``reasons`` and ``label`` (``PASS``, ``FAIL``,
    ``PASS (underpowered: ...)`` or ``INCONCLUSIVE (...)``, see
    :func:`pytest_pbs.core.verdict.verdict_label`)."""
    return {
        "passed": verdict.passed,
        "reasons": list(verdict.reasons),
        "label": verdict_label(analysis, verdict),
    }


def write_report(path: str | Path, report: Mapping[str, object]) -> None:
    """Write a report dict as indented JSON, atomically.

    Raises
    ------
    ValueError
        If the report holds a NaN or infinite number.
    OSError
        If the file cannot be written (the previous file, if any, is left as it was).
    """
    write_json_document(path, report)


def read_report(path: str | Path) -> ReportJson:
    """Read and validate one report JSON.

    Raises
    ------
    PbsInputError
        If the file is missing, not JSON, or breaks the report schema (e.g. a cell outside the
        grid, a bound that is not a number, a cell without ``n``); the message names the file
        and the field.
    """
    # validated against report.schema.json, whose keys and types ReportJson restates
    return cast(ReportJson, read_json_document(path, "report"))


def read_reports(path: str | Path) -> dict[str, ReportJson]:
    """Reports by test key from one ``.report.json`` or a directory of them."""
    target = Path(path)
    files = sorted(target.glob("*.report.json")) if target.is_dir() else [target]
    if not files:
        raise PbsInputError(f"{target}: directory holds no *.report.json")
    reports: dict[str, ReportJson] = {}
    for file in files:
        report = read_report(file)
        reports[str(report.get("test") or file.name)] = report
    return reports
