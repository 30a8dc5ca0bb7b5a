"""Evaluate one pbs test: cell payloads in, a typed result out (statistics, gate, verdict, report).

Pure: no file is read or written and no simulator is touched. The session gathers the payloads
(and, for a multi-stage strategy's last stage, the rollouts of the earlier stages); :mod:`emit
<pytest_pbs.report.emit>` writes what :func:`evaluate` returns.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

from pytest_pbs.core.analysis import Analysis, analyze
from pytest_pbs.core.documents import ControlJson, LeafFieldsJson, ReportJson, ReportMetaJson
from pytest_pbs.core.factors import Level
from pytest_pbs.core.gate import BaselineGate, FailExpression, FamilyGate
from pytest_pbs.core.payload import CellPayload
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.search import get_strategy
from pytest_pbs.core.seeding import Position
from pytest_pbs.core.topview import TopView
from pytest_pbs.core.verdict import (
    Verdict,
    check_error_rate,
)
from pytest_pbs.core.workspace import Grid
from pytest_pbs.options import PbsSettings
from pytest_pbs.report.json_report import report_dict, verdict_json
from pytest_pbs.report.manifest import build_manifest
from pytest_pbs.results.gating import Baseline, check_baseline_fits, gate_reasons

__all__ = ["Baseline", "CellPayloads", "Evaluation", "check_baseline_fits", "evaluate", "stage_of"]

Cell = tuple[int, int]


@dataclass(frozen=True)
class CellPayloads:
    """Everything the workers sent for one pbs test.

    Attributes
    ----------
    key : str
        Test id without the cell parameter.
    cells : mapping
        ``(row, col) -> CellPayload`` of the distractor arm.
    control : mapping
        The same for the control arm (distractor removed), possibly empty.
    """

    key: str
    cells: Mapping[Cell, CellPayload]
    control: Mapping[Cell, CellPayload] = field(default_factory=dict)

    @cached_property
    def settings(self) -> PbsSettings:
        """The test's settings (every cell carries the same, parsed once; the workspace from
        a cell that took it from its scene, when the marker gave none)."""
        cells = [self.cells[cell] for cell in sorted(self.cells)]
        known = [p for p in cells if p["settings"].get("workspace") is not None]
        return PbsSettings.from_json((known or cells)[0]["settings"])


@dataclass(frozen=True)
class Evaluation:
    """The outcome of one pbs test after all its cells ran (nothing written yet).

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
        The report JSON (method contract plus verdict, gate and control arm).
    records : tuple of RolloutRecord
        Every rollout analysed, in canonical order (the rollout log's body).
    stage_records : tuple of RolloutRecord
        This run's rollouts only (what a multi-stage strategy keeps for its next stage).
    gate : BaselineGate, FamilyGate or None
        The comparison with a baseline or stored run (or a family of them), when one was given
        (not for an early decision against a baseline: its section is ``early_stop``).
    control : dict or None
        Summary of the control arm (distractor removed), when it ran.
    manifest : dict or None
        The demo-collection manifest (None for an unfinished multi-stage search).
    top_view : TopView or None
        The scene's top view the worker shipped, for the HTML report and placement guide.
    stage : int
        The stage this run was of a multi-stage strategy (0 for ``uniform``).
    stage_note : str or None
        Set while a multi-stage strategy has stages left (the run is not gated then).
    usage_errors : tuple of str
        Usage errors found while evaluating (e.g. a baseline from another grid).
    analysis_s : float
        Seconds the statistics took.
    """

    key: str
    settings: PbsSettings
    analysis: Analysis
    verdict: Verdict
    missing_cells: tuple[Cell, ...]
    report: ReportJson
    records: tuple[RolloutRecord, ...]
    stage_records: tuple[RolloutRecord, ...] = ()
    gate: BaselineGate | FamilyGate | None = None
    control: ControlJson | None = None
    manifest: dict[str, object] | None = None
    top_view: TopView | None = None
    stage: int = 0
    stage_note: str | None = None
    usage_errors: tuple[str, ...] = ()
    analysis_s: float = 0.0

    @property
    def finished(self) -> bool:
        """False while a multi-stage strategy has stages left."""
        return self.stage_note is None


def stage_of(payloads: CellPayloads) -> tuple[int, int]:
    """``(stage, n_stages)`` of the run the payloads came from (``(0, 1)`` for ``uniform``)."""
    settings = payloads.settings
    n_stages = get_strategy(settings.strategy).n_stages if settings.strategy != "uniform" else 1
    stage = max(int(p.get("stage", 0)) for p in payloads.cells.values())
    return stage, n_stages


def _canonical(records: list[RolloutRecord]) -> list[RolloutRecord]:
    # the permutation test must not depend on worker count or test order
    return sorted(
        records,
        key=lambda r: (
            r.extra.get("stage", 0),
            r.cell or (-1, -1),
            r.k if r.k is not None else -1,
            r.x,
            r.y,
        ),
    )


def _records(payloads: CellPayloads) -> tuple[list[RolloutRecord], list[Cell]]:
    records: list[RolloutRecord] = []
    infeasible: list[Cell] = []
    for cell in sorted(payloads.cells):
        payload = payloads.cells[cell]
        if not payload.get("feasible", True):
            infeasible.append(cell)
        records.extend(
            RolloutRecord.from_json(obj, f"{payloads.key} cell r{cell[0]}c{cell[1]}")
            for obj in payload["records"]
        )
    return records, infeasible


_LABELS: tuple[Literal["scene", "policy", "instruction"], ...] = ("scene", "policy", "instruction")


def _scene_meta(cells: Mapping[Cell, CellPayload]) -> ReportMetaJson:
    """``scene`` / ``policy`` / ``instruction`` labels that the test attached to its cells."""
    meta: ReportMetaJson = {}
    for payload in cells.values():
        for name in _LABELS:
            value = payload.get("labels", {}).get(name)
            if value is not None and name not in meta:
                meta[name] = value
    return meta


def _top_view(cells: Mapping[Cell, CellPayload]) -> TopView | None:
    for cell in sorted(cells):
        encoded = cells[cell].get("top_view")
        if encoded:
            return TopView.from_json(encoded)
    return None


def _demo_draws(cells: Mapping[Cell, CellPayload]) -> dict[Cell, list[Position | None]] | None:
    draws: dict[Cell, list[Position | None]] = {}
    for cell, payload in cells.items():
        shipped = payload.get("demo_draws")
        if shipped is None:
            return None  # a payload from a worker that did not draw: let the manifest sample
        draws[cell] = [
            None if d is None else Position(float(d[0]), float(d[1]), int(d[2]), k, *cell)
            for k, d in enumerate(shipped)
        ]
    return draws


def control_summary(control: Mapping[Cell, CellPayload], grid: Grid) -> ControlJson | None:
    """Failure rates of the control arm (distractor removed), overall and per cell, and its
    error outcomes (``errors``: cell, k, seed, position and message of each)."""
    if not control:
        return None
    n = [[0] * grid.n for _ in range(grid.n)]
    failures = [[0] * grid.n for _ in range(grid.n)]
    errors = 0
    listed: list[dict[str, object]] = []
    for (row, col), payload in sorted(control.items()):
        for obj in payload["records"]:
            if obj.get("error") is not None:
                errors += 1
                listed.append(
                    {
                        "cell": [row, col],
                        **{key: obj[key] for key in ("k", "seed") if obj.get(key) is not None},
                        "x": obj["x"],
                        "y": obj["y"],
                        "error": str(obj["error"]),
                    }
                )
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
        "errors": listed,
    }


@dataclass(frozen=True)
class _Coverage:
    """Which cells the statistics lack: not run at all, or run without a single record."""

    missing: tuple[Cell, ...]
    empty: tuple[Cell, ...]
    all_rejected: bool


def _coverage(payloads: CellPayloads, grid: Grid) -> _Coverage:
    cells = payloads.cells
    # a cell that ran but recorded nothing (returned early, skipped, feasible= raised) is as
    # good as missing; a cell the scene admits no placement in is not
    empty = tuple(
        cell
        for cell in sorted(cells)
        if not cells[cell]["records"]
        and cells[cell].get("feasible", True)
        and not cells[cell].get("rejected_by_feasible", False)
    )
    return _Coverage(
        missing=tuple(cell for cell in grid.cells() if cell not in cells),
        empty=empty,
        all_rejected=bool(cells)
        and all(p.get("rejected_by_feasible", False) for p in cells.values()),
    )


def _coverage_reasons(coverage: _Coverage, grid: Grid, any_records: bool) -> list[str]:
    reasons = []
    if coverage.missing:
        reasons.append(
            f"{len(coverage.missing)} of {grid.n_cells} cells did not report (not run, setup "
            "error or interrupted): the statistics cover only the cells that ran"
        )
    if coverage.empty:
        empty = coverage.empty
        names = ", ".join(f"r{r}c{c}" for r, c in empty[:8]) + (" ..." if len(empty) > 8 else "")
        reasons.append(
            f"{len(empty)} of {grid.n_cells} cells recorded no rollout ({names}: the test "
            "failed, returned early, was skipped or feasible= raised): the map is incomplete"
        )
    if coverage.all_rejected:
        reasons.append(
            "feasible= rejected every draw of every cell: check the workspace and the "
            "feasibility test (nothing could be placed)"
        )
    elif not any_records:
        reasons.append(
            "no rollout was recorded: run them with pbs_cell.run(scene, policy) or record "
            "each with pbs_cell.record(position, failed=...) in the test"
        )
    return reasons


def _error_rate_reason(
    analysis: Analysis, control: ControlJson | None, max_error_rate: float | None
) -> str | None:
    n_errors, n_rollouts = analysis.n_errors, analysis.n_rollouts
    if control is not None:
        n_errors += int(control["n_errors"])
        n_rollouts += int(control["n_rollouts"])
    return check_error_rate(n_errors, n_rollouts, max_error_rate)


def _leaf_fields(
    records: Sequence[RolloutRecord], settings: PbsSettings, grid: Grid
) -> LeafFieldsJson | None:
    """The mixed-resolution report fields of a finished refining search (else None)."""
    from pytest_pbs.core.analysis import permutation_rng
    from pytest_pbs.core.leaves import leaves_report
    from pytest_pbs.core.search.base import feasible_cells
    from pytest_pbs.core.search.refine import RefineStrategy

    strategy = get_strategy(settings.strategy)
    if not isinstance(strategy, RefineStrategy):
        return None
    selection = strategy.select_records(
        grid,
        settings.grid * settings.grid * settings.k,
        records,
        settings.seed,
        feasible_cells(grid, settings.seed, settings.feasible),
        permutation_rng(settings.seed),
        max_window=settings.max_window,
        permutations=settings.permutations,
        alpha=settings.alpha,
    )
    return leaves_report(selection, grid)


def _level_seed(settings: PbsSettings, levels: Mapping[str, Level]) -> int:
    """The seed a level combination drew its positions (and demo positions) from."""
    from pytest_pbs.core.factors import level_indices, level_seed

    return level_seed(settings.seed, level_indices(settings.factors, levels))


def evaluate(
    payloads: CellPayloads,
    *,
    baseline: Baseline | None = None,
    compare_fail: Sequence[FailExpression] = (),
    earlier_stages: Sequence[RolloutRecord] = (),
    n_demos: int = 40,
    command: str | None = None,
    max_error_rate: float | None = None,
    early_stop: Mapping[str, object] | None = None,
) -> Evaluation:
    """Analyse one pbs test, gate it and build its report and manifest (no I/O).

    Parameters
    ----------
    payloads
        The cells' payloads.
    baseline
        Report to gate against (``--pbs-baseline`` / ``--pbs-compare``), if any.
    compare_fail
        Thresholds on the change against the baseline.
    earlier_stages
        Rollouts of the earlier stages of a multi-stage strategy (its last stage only).
    n_demos
        Demonstrations the manifest asks for.
    command
        The invocation, recorded as the report's ``reproduce``.
    max_error_rate
        Fail when more than this share of the rollouts (both arms) errored
        (``--pbs-max-error-rate``; None: not checked).
    early_stop
        The ``early_stop`` section of a ``--pbs-early-stop`` run
        (:meth:`~pytest_pbs.results.early_stop.EarlyStopTracker.summary`): its decision replaces the
        fixed-sample scan check, and it goes into the report.

    Returns
    -------
    Evaluation
        Never raises for a bad baseline: that becomes a usage error in the result.
    """
    key = payloads.key
    settings = payloads.settings
    grid = Grid(settings.require_workspace(), settings.grid)
    own, infeasible = _records(payloads)
    stage, stage_note, records = _stage(payloads, own, earlier_stages)
    started = time.perf_counter()
    analysis = _analyze(records, grid, settings, infeasible)
    analysis_s = time.perf_counter() - started
    coverage = _coverage(payloads, grid)
    meta, levels, control = _report_meta(payloads, grid, coverage, command)
    current = report_dict(analysis, meta=meta)
    if early_stop is not None:
        current["early_stop"] = dict(early_stop)
    if stage_note is None and records and (leaf := _leaf_fields(records, settings, grid)):
        current = {**current, **leaf}

    gate: BaselineGate | FamilyGate | None = None
    usage_errors: list[str] = []
    error_reason = _error_rate_reason(analysis, control, max_error_rate)
    reasons = [error_reason] if error_reason else []
    if not error_reason:  # a broken set-up gives no blind-spot verdict, so none is said
        reasons, gate, usage_errors = gate_reasons(
            analysis, settings, current, baseline, compare_fail, early_stop
        )
    reasons += _coverage_reasons(coverage, grid, bool(records))
    if stage_note is not None:
        reasons = []  # an unfinished search is not gated
        current["stage_note"] = stage_note
    verdict = Verdict(not reasons, tuple(reasons))
    current["verdict"] = verdict_json(analysis, verdict)
    return Evaluation(
        key=key,
        settings=settings,
        analysis=analysis,
        verdict=verdict,
        missing_cells=coverage.missing,
        report=current,
        records=tuple(records),
        stage_records=tuple(_canonical(list(own))),
        gate=gate,
        control=control,
        manifest=None if stage_note else _manifest(payloads, current, levels, n_demos),
        top_view=_top_view(payloads.cells),
        stage=stage,
        stage_note=stage_note,
        usage_errors=tuple(usage_errors),
        analysis_s=analysis_s,
    )


def _analyze(
    records: Sequence[RolloutRecord], grid: Grid, settings: PbsSettings, infeasible: list[Cell]
) -> Analysis:
    return analyze(
        records,
        grid,
        select=settings.select,
        max_window=settings.max_window,
        alpha=settings.alpha,
        permutations=settings.permutations,
        seed=settings.seed,
        infeasible_cells=infeasible,
    )


def _stage(
    payloads: CellPayloads, own: list[RolloutRecord], earlier_stages: Sequence[RolloutRecord]
) -> tuple[int, str | None, list[RolloutRecord]]:
    """The strategy stage these payloads ran, a note when it is not the last (an unfinished
    search is reported, not gated), and the records to analyse (every stage's at the last)."""
    stage, n_stages = stage_of(payloads)
    if stage < n_stages - 1:
        note = (
            f"stage {stage + 1} of {n_stages} of strategy {payloads.settings.strategy!r} done "
            f"({len(own)} rollouts kept); run the same command again for stage {stage + 2}"
        )
        return stage, note, _canonical(list(own))
    return stage, None, _canonical(list(earlier_stages) + own)


def _report_meta(
    payloads: CellPayloads, grid: Grid, coverage: _Coverage, command: str | None
) -> tuple[ReportMetaJson, dict[str, Level] | None, ControlJson | None]:
    """The report's fields beside the analysis, the test's factor levels (None without
    factors) and the control arm's summary (None without one)."""
    meta: ReportMetaJson = {
        "test": payloads.key,
        "settings": payloads.settings.to_json(),
        "missing_cells": [list(c) for c in coverage.missing],
        "empty_cells": [list(c) for c in coverage.empty],
        "reproduce": command,
    }
    meta.update(_scene_meta(payloads.cells))
    levels = next((dict(p["levels"]) for p in payloads.cells.values() if "levels" in p), None)
    if levels is not None:  # one level combination of a test with factors
        meta["levels"] = levels
    control = control_summary(payloads.control, grid)
    if control is not None:
        meta["control"] = control
    return meta, levels, control


def _manifest(
    payloads: CellPayloads,
    current: ReportJson,
    levels: dict[str, Level] | None,
    n_demos: int,
) -> dict[str, object]:
    """The demonstration manifest of a finished search."""
    settings = payloads.settings
    manifest = build_manifest(
        current,
        scene_name=current.get("scene"),
        instruction=current.get("instruction"),
        policy=current.get("policy"),
        feasible=settings.feasible,
        n_demos=n_demos,
        seed=settings.seed if levels is None else _level_seed(settings, levels),
        draws=_demo_draws(payloads.cells),
    )
    if levels is not None:
        manifest["levels"] = levels
    return manifest
