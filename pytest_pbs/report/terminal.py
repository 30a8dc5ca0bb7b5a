"""Plain-text summary of a PBS run: numbers, regions, an ASCII heatmap, the verdict."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pytest_pbs.core.analysis import Analysis
from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.verdict import Verdict, power_line, verdict_label

#: What each status of the baseline section says (``core/gate/baseline.py``'s RegionStatus).
GATE_LABELS = {
    "new": "new blind spot",
    "grew": "blind spot GREW",
    "moved to": "blind spot MOVED here",
    "known": "known blind spot, no significant change",
    "rise": "known blind spot, failure ROSE",
    "moved": "known blind spot, moved away",
    "shrank": "known blind spot, shrank",
    "gone": "known blind spot, gone",
}


def _fmt(value: float | None, spec: str = ".3f") -> str:
    return "n/a" if value is None else format(value, spec)


def _window(asked: int, n: int) -> str:
    """The largest window the scan used: ``W x W`` cells, at most the grid's ``N x N``."""
    side = min(asked, n)
    return f"{side}x{side}"


def ascii_heatmap(analysis: Analysis) -> list[str]:
    """Cell failure rates in percent, top row = largest y; selected cells in brackets.

    ``--`` marks a cell without rollouts, ``xx`` a cell with no feasible placement.
    """
    n = analysis.grid.n
    lines = ["      " + "".join(f"  c{c:<3d}" for c in range(n))]
    for row in reversed(range(n)):
        parts = []
        for col in range(n):
            cell = analysis.cell(row, col)
            if not cell.feasible:
                text = "  xx "
            elif cell.fr is None:
                text = "  -- "
            else:
                pct = round(100 * cell.fr)
                text = f"[{pct:3d}]" if cell.selected else f" {pct:3d} "
            parts.append(text)
        lines.append(f"  r{row:<2d} " + " ".join(parts))
    lines.append("  (failure rate %, row 0 = smallest y; [..] = selected cell)")
    return lines


def format_summary(
    title: str,
    analysis: Analysis,
    verdict: Verdict | None = None,
    reproduce: str | None = None,
    gate: Mapping[str, Any] | None = None,
    control: Mapping[str, object] | None = None,
) -> str:
    """Human-readable summary of one run.

    Parameters
    ----------
    title
        Heading (test id or log file).
    analysis
        The statistics.
    verdict
        The gate's verdict, if any.
    reproduce
        A command line that reproduces the run.
    gate
        The report's ``baseline`` section (regions marked new / known / rise / gone).
    control
        The report's ``control`` section (the arm with the distractor removed).
    """
    lines = [f"{title}", _numbers_line(analysis)]
    lines.append(
        f"  selection {analysis.selection}: {sum(c.selected for c in analysis.cells)} cells"
    )
    if analysis.note:
        lines.append(f"  note: {analysis.note}")
    power = power_line(analysis)
    if power is not None:
        lines.append(f"  {power}")
    lines.extend(_region_lines(analysis))
    lines.extend(ascii_heatmap(analysis))
    if control is not None and control.get("fr") is not None:
        lines.append(
            f"  control arm (distractor removed, same seeds): FR {control['fr']:.3f} over "
            f"{control['n_rollouts']} rollouts vs FR {_fmt(analysis.fr)} with the distractor"
        )
    if gate is not None:
        lines.extend(_gate_lines(gate))
    if verdict is not None:
        lines.extend(_verdict_lines(analysis, verdict))
    lines.append(f"  seed {analysis.seed}" + (f"; reproduce: {reproduce}" if reproduce else ""))
    return "\n".join(lines)


def _numbers_line(analysis: Analysis) -> str:
    """Rollouts, failures, errors, FR, region LLR, Moran's I and the scan's p on one line."""
    scan = analysis.scan
    return (
        f"  rollouts {analysis.n_rollouts} (failures {analysis.failures}, errors "
        f"{analysis.n_errors})  FR {_fmt(analysis.fr)}  region LLR {analysis.region_llr:.3f}  "
        f"Moran's I {_fmt(analysis.morans_i)}"
        + (
            f" (one-sided clustering p {analysis.morans_p_clustering:.3g})"
            if analysis.morans_p_clustering is not None
            else ""
        )
        + "  scan p "
        f"{'n/a' if scan is None else format(scan.p_value, '.4g')}"
        + (
            f" (max window {_window(scan.max_window, analysis.grid.n)}, {scan.permutations} perms)"
            if scan is not None
            else ""
        )
    )


def _region_lines(analysis: Analysis) -> list[str]:
    """One line per selected region (cells, world bounds, LLR, rates), or that there is none."""
    lines = []
    for region in analysis.regions:
        cells = " ".join(f"r{r}c{c}" for r, c in region.cells)
        x0, x1, y0, y1 = region.bounds
        lines.append(
            f"  region {region.id}: cells {cells}  x [{x0:.3f}, {x1:.3f}] y [{y0:.3f}, {y1:.3f}]"
            f"  LLR {region.llr:.3f}  p_in {region.p_in:.3f} vs p_out {region.p_out:.3f}"
        )
    if not analysis.regions:
        lines.append("  no region selected")
    return lines


def _gate_lines(gate: Mapping[str, Any]) -> list[str]:
    """The regions of the comparison with the baseline, each with its status."""
    lines = [f"  compared with {gate['source']}:"]
    for region in gate["regions"]:
        cells = " ".join(f"r{r}c{c}" for r, c in region["cells"])
        x0, x1, y0, y1 = region["bounds"]
        where = f"x [{x0:.3f}, {x1:.3f}] y [{y0:.3f}, {y1:.3f}]"
        label = GATE_LABELS.get(region["status"], region["status"])
        lines.append(f"    {label}: cells {cells}  {where}")
    if not gate["regions"]:
        lines.append("    no region in either run")
    lines.extend(f"    note: {note}" for note in gate.get("notes", []))
    return lines


def _verdict_lines(analysis: Analysis, verdict: Verdict) -> list[str]:
    """The verdict, with the reasons of a FAIL."""
    if verdict.passed:
        label = verdict_label(analysis, verdict)
        if label == "PASS":
            label = "PASS (no blind spot above the thresholds)"
        return [f"  verdict: {label}"]
    return ["  verdict: FAIL", *(f"    - {reason}" for reason in verdict.reasons)]


def early_stop_line(section: Mapping[str, Any]) -> str:
    """One line for the terminal and HTML: where the run stopped and with how many rollouts."""
    stages, stopped = section["stages"], section.get("stopped_at")
    used, budget = section["n_rollouts"], section["budget"]
    share = f"{100 * used / budget:.0f}%" if budget else "-"
    if stopped is None:
        return (
            f"early stop: not settled (the run ended after {len(section['looks'])} of {stages} "
            f"decided stages, {used} of {budget} rollouts)"
        )
    word = {"fail": "FAIL", "pass": "PASS"}.get(section.get("decision") or "", "?")
    early = "settled" if stopped < stages else "decided at the last stage"
    text = (
        f"early stop: {word} {early}: stage {stopped} of {stages}, {used} of {budget} rollouts "
        f"({share} of the budget)"
    )
    if section.get("ignored_rollouts"):
        text += f"; {section['ignored_rollouts']} rollouts that ran after it are not counted"
    return text


def leaf_region_lines(report: ReportJson) -> list[str]:
    """Lines for the regions below the grid of a mixed-resolution report (else none)."""
    if "leaf_regions" not in report:
        return []
    resolution = report.get("resolution")
    finest = resolution.get("finest_grid") if resolution else None
    regions = report.get("leaf_regions") or []
    lines = [f"  below the grid (leaves down to {finest} x {finest}): {len(regions)} region(s)"]
    for region in regions:
        x0, x1, y0, y1 = region["bounds"]
        lines.append(
            f"  leaf region {region['id']}: {len(region['leaves'])} leaves  x [{x0:.3f}, "
            f"{x1:.3f}] y [{y0:.3f}, {y1:.3f}]  LLR {region['llr']:.3f}  p_in "
            f"{region['p_in']:.3f} vs p_out {region['p_out']:.3f}"
        )
    return lines
