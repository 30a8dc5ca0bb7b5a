"""The gate part of a test's evaluation: what a baseline is, whether it can gate a test, and
the verdict's reasons from the scan, the early decision or the baseline gate (two-sample
against one run, the family gate against several). Pure, like :mod:`~pytest_pbs.results.
evaluation` that calls it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pytest_pbs.core.analysis import Analysis
from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.gate import (
    BaselineGate,
    FailExpression,
    FamilyGate,
    RunSummary,
    gate_against_baseline,
    gate_against_family,
)
from pytest_pbs.core.verdict import Thresholds, check_fr, check_region_llr, check_scan
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import PbsSettings

__all__ = ["Baseline", "check_baseline_fits", "early_stop_reason", "gate_reasons"]


@dataclass(frozen=True)
class Baseline:
    """A report to gate against and where it came from (named in messages), or a family.

    Attributes
    ----------
    report : mapping
        The report (a family's first member's, for ``--pbs-compare-fail``).
    source : str
        Where it came from.
    family : tuple of Baseline
        The members of a family of retrained checkpoints (empty for one run).
    """

    report: ReportJson
    source: str
    family: tuple[Baseline, ...] = ()

    @property
    def members(self) -> tuple[Baseline, ...]:
        """The runs: the family's members, or this one."""
        return self.family or (self,)

    @classmethod
    def of(cls, group: Sequence[Baseline]) -> Baseline:
        """One baseline, or a family of several."""
        if len(group) == 1:
            return group[0]
        names = ", ".join(member.source for member in group)
        return cls(group[0].report, f"a family of {len(group)} runs: {names}", tuple(group))


def check_baseline_fits(baseline: Baseline, settings: PbsSettings, test_name: str) -> None:
    """Refuse, before any rollout runs, a baseline that is malformed or from another grid or
    workspace than the test's settings (the message names the baseline's source), and, with
    early stop, one whose rollouts cannot pair with this run's.

    Raises
    ------
    PbsInputError
        If the baseline cannot gate this test.
    """
    for member in baseline.members:
        summary = RunSummary.from_report(dict(member.report), member.source)
        if summary.grid != settings.grid:
            raise PbsInputError(
                f"baseline {member.source} has a {summary.grid}x{summary.grid} grid, "
                f"{test_name} runs {settings.grid}x{settings.grid}: compare runs on the same grid"
            )
        if settings.workspace is None:  # the scene's: compared once the run has it
            continue
        ours = settings.workspace.as_tuple()
        if any(
            abs(a - b) > 1e-9 * max(1.0, abs(a))
            for a, b in zip(summary.workspace, ours, strict=True)
        ):
            raise PbsInputError(
                f"baseline {member.source} covers workspace {list(summary.workspace)}, "
                f"{test_name} {list(ours)}: compare runs on the same workspace"
            )
    if settings.early_stop:
        _check_early_stop_baseline(baseline, settings, test_name)


def _check_early_stop_baseline(baseline: Baseline, settings: PbsSettings, test_name: str) -> None:
    """Early stop against a baseline pairs each rollout with the baseline's of the same seed."""
    if len(baseline.members) > 1:
        raise PbsInputError(
            f"early stop of {test_name} against {baseline.source}: the family gate is a "
            "fixed-sample test; give one --pbs-baseline, or drop --pbs-early-stop"
        )
    summary = RunSummary.from_report(dict(baseline.report), baseline.source)
    if summary.run_seed != settings.seed or summary.outcomes is None:
        raise PbsInputError(
            f"early stop of {test_name} against {baseline.source}: the early decision pairs "
            f"each rollout with the baseline's of the same seed, but the baseline ran with "
            f"seed {summary.run_seed} and this run with {settings.seed}"
            + ("" if summary.outcomes is not None else " (and it has no per-rollout outcomes)")
            + f"; run with --pbs-seed={summary.run_seed}, or drop --pbs-early-stop"
        )


def gate_reasons(
    analysis: Analysis,
    settings: PbsSettings,
    current: ReportJson,
    baseline: Baseline | None,
    compare_fail: Sequence[FailExpression],
    early_stop: Mapping[str, object] | None = None,
) -> tuple[list[str], BaselineGate | FamilyGate | None, list[str]]:
    """``(reasons, gate, usage errors)``: the thresholds, then the scan, the early decision or
    the baseline gate (two-sample against one run, the family gate against several)."""
    thresholds = Thresholds(settings.alpha, settings.max_fr, settings.max_llr)
    reasons = [
        m
        for m in (
            check_fr(analysis, thresholds.max_fr),
            check_region_llr(analysis, thresholds.max_llr),
        )
        if m
    ]
    if baseline is None and early_stop is not None and early_stop.get("stopped_at"):
        return [r for r in [early_stop_reason(early_stop)] if r] + reasons, None, []
    if baseline is None:
        scan_reason = check_scan(analysis, thresholds.alpha)
        return ([scan_reason] if scan_reason else []) + reasons, None, []
    thresholds_hit = [m for e in compare_fail if (m := e.fails(dict(baseline.report), current))]
    if early_stop is not None and early_stop.get("against"):
        # the sequential paired test spent the gate's alpha: it alone decides
        reason = baseline_early_stop_reason(early_stop)
        return [*([reason] if reason else []), *reasons, *thresholds_hit], None, []
    try:
        gate = _baseline_gate(current, baseline, settings.alpha)
    except PbsInputError as exc:
        return [*reasons, str(exc)], None, [f"pytest-pbs: {exc}"]
    current["baseline"] = (
        _family_json(gate, baseline.source)
        if isinstance(gate, FamilyGate)
        else _gate_json(gate, baseline.source)
    )
    return [*reasons, *gate.reasons, *thresholds_hit], gate, []


def _baseline_gate(
    current: ReportJson, baseline: Baseline, alpha: float
) -> BaselineGate | FamilyGate:
    """The two-sample gate against one run, the family gate against several."""
    summary = RunSummary.from_report(current, "this run")
    runs = [RunSummary.from_report(dict(b.report), b.source) for b in baseline.members]
    if len(runs) > 1:
        return gate_against_family(summary, runs, alpha)
    return gate_against_baseline(summary, runs[0], alpha)


def _family_json(gate: FamilyGate, source: str) -> dict[str, object]:
    """The report's ``baseline`` section against a family: within or beyond retrain variation."""
    return {
        "source": source,
        "passed": gate.passed,
        "family": True,
        "summary": gate.summary,
        "notes": [gate.summary],
        "regions": [
            {"cells": [list(c) for c in ch.cells], "bounds": list(ch.bounds), "status": ch.kind}
            for ch in gate.changes
        ],
        "retrain_variation": {
            "fr_family": list(gate.fr_family),
            "fr": gate.fr,
            "checkpoint_sd": gate.model.sigma_a,
            "cell_sd": gate.model.tau,
            "range_cells": gate.model.ell,
            "window_dispersion": list(gate.dispersion),
        },
        "p_values": {"scan": gate.scan_p, "regions": list(gate.region_p), "fr": gate.fr_p},
        "replicates": gate.replicates,
    }


def baseline_early_stop_reason(section: Mapping[str, Any]) -> str | None:
    """The FAIL reason of the early decision against a baseline that crossed its boundary, or
    that never settled (a run that ended before its last stage is decided gets no verdict)."""
    if section.get("stopped_at") is None:
        return (
            f"the early decision against the baseline {section['against']} did not settle: "
            f"{len(section.get('looks') or [])} of {section['stages']} stages decided (the run "
            "ended early), so the gate gives no pass"
        )
    if section.get("decision") != "fail" or not section.get("looks"):
        return None
    look = section["looks"][-1]
    where = section.get("strongest") or {}
    cells = " ".join(f"r{r}c{c}" for r, c in where.get("cells", []))
    return (
        f"failure rose against the baseline {section['against']}: the early-stop paired scan's "
        f"statistic {look['statistic']:.3f} > {look['reject_boundary']:.3f} at stage "
        f"{look['stage']} of {section['stages']} (alpha spent {look['alpha_spent']:.4g} of "
        f"{section['alpha']:g})" + (f"; the strongest rise in cells {cells}" if cells else "")
    )


def early_stop_reason(section: Mapping[str, Any]) -> str | None:
    """The FAIL reason of a group-sequential scan that crossed its rejection boundary."""
    if section.get("decision") != "fail" or not section.get("looks"):
        return None
    look = section["looks"][-1]
    return (
        f"significant blind spot: the early-stop scan's max LLR {look['statistic']:.3f} > "
        f"{look['reject_boundary']:.3f} at stage {look['stage']} of {section['stages']} "
        f"(alpha spent {look['alpha_spent']:.4g} of {section['alpha']:g})"
    )


def _gate_json(gate: BaselineGate, source: str) -> dict[str, object]:
    """The report's ``baseline`` section: each change (new, grew, moved to) and each known
    blind spot (known, rise, moved, shrank, gone), the notes and the tests."""
    return {
        "source": source,
        "passed": gate.passed,
        "paired": gate.paired,
        "regions": [
            {
                "cells": [list(c) for c in r.cells],
                "bounds": list(r.bounds),
                "status": r.status,
                "p_value": r.p_value,
                "next_to": [list(c) for c in r.next_to],
            }
            for r in gate.regions
        ],
        "notes": list(gate.notes),
        "tests": list(gate.tests),
        "permutations": gate.permutations,
    }
