"""Comparing PBS runs: new blind spots against a baseline, per-cell regressions (Fisher + Holm).

Works on report dicts (METHOD section 6 schema) so that a baseline from any earlier run, any
seed, any machine, can be compared with the current one, as long as grid and workspace match.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import fisher_exact

from pytest_pbs.errors import PbsInputError

#: Workspaces whose bounds differ by less than this (metres) are the same workspace.
_WORKSPACE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class RunSummary:
    """The parts of a report that a comparison needs.

    Attributes
    ----------
    source : str
        Where the report came from (file, store id), named in messages.
    grid : int
        Grid size N.
    workspace : tuple of float
        ``(xmin, xmax, ymin, ymax)``.
    n, failures : numpy.ndarray
        ``N x N`` rollouts and failures per cell.
    regions : tuple of frozenset of (row, col)
        Cells of each region.
    region_bounds : tuple of tuple of float
        World bounds of each region.
    fr : float or None
        Overall failure rate.
    region_llr : float
        LLR of the union of selected cells.
    scan_p : float or None
        Scan p-value.
    scene : str or None
        Scene name, when the report records one.
    """

    source: str
    grid: int
    workspace: tuple[float, float, float, float]
    n: np.ndarray
    failures: np.ndarray
    regions: tuple[frozenset[tuple[int, int]], ...]
    region_bounds: tuple[tuple[float, float, float, float], ...]
    fr: float | None
    region_llr: float
    scan_p: float | None
    scene: str | None

    @classmethod
    def from_report(cls, report: Mapping[str, Any], source: str) -> RunSummary:
        """Validate a report dict; errors name ``source`` and the offending field."""
        try:
            grid = int(report["grid"])
            workspace = tuple(float(v) for v in report["workspace"])
            if len(workspace) != 4:
                raise ValueError("workspace needs 4 numbers")
            n = np.zeros((grid, grid), dtype=np.int64)
            failures = np.zeros((grid, grid), dtype=np.int64)
            for cell in report["cells"]:
                r, c = int(cell["row"]), int(cell["col"])
                n[r, c] = int(cell["n"])
                failures[r, c] = int(cell["failures"])
            regions = tuple(
                frozenset((int(rc[0]), int(rc[1])) for rc in region["cells"])
                for region in report["regions"]
            )
            bounds = tuple(
                tuple(float(v) for v in region["bounds"]) for region in report["regions"]
            )
            fr = report.get("fr")
            scan_p = report.get("scan_p")
            return cls(
                source=source,
                grid=grid,
                workspace=workspace,  # type: ignore[arg-type]
                n=n,
                failures=failures,
                regions=regions,
                region_bounds=bounds,  # type: ignore[arg-type]
                fr=None if fr is None else float(fr),
                region_llr=float(report.get("region_llr", 0.0)),
                scan_p=None if scan_p is None else float(scan_p),
                scene=report.get("scene"),
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise PbsInputError(
                f"{source}: not a pytest-pbs report ({type(exc).__name__}: {exc}); expected the "
                "report JSON schema with grid, workspace, cells and regions"
            ) from None


def check_compatible(current: RunSummary, baseline: RunSummary) -> None:
    """Raise :class:`PbsInputError` (naming the baseline) unless both runs share grid,
    workspace and scene."""
    if current.grid != baseline.grid:
        raise PbsInputError(
            f"baseline {baseline.source} has a {baseline.grid}x{baseline.grid} grid, this run "
            f"{current.grid}x{current.grid}: compare runs on the same grid"
        )
    if any(
        abs(a - b) > _WORKSPACE_TOLERANCE
        for a, b in zip(current.workspace, baseline.workspace, strict=True)
    ):
        raise PbsInputError(
            f"baseline {baseline.source} covers workspace {list(baseline.workspace)}, this run "
            f"{list(current.workspace)}: compare runs on the same workspace"
        )
    if current.scene and baseline.scene and current.scene != baseline.scene:
        raise PbsInputError(
            f"baseline {baseline.source} is from scene {baseline.scene!r}, this run from "
            f"{current.scene!r}"
        )


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm step-down adjusted p-values (family-wise error control)."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i])
    adjusted = [1.0] * m
    running = 0.0
    for rank, index in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[index]))
        adjusted[index] = running
    return adjusted


def rise_p_value(fail_before: int, n_before: int, fail_after: int, n_after: int) -> float:
    """One-sided Fisher exact p-value that the failure rate rose from before to after."""
    if n_before == 0 or n_after == 0:
        return 1.0
    table = [[fail_after, n_after - fail_after], [fail_before, n_before - fail_before]]
    return float(fisher_exact(table, alternative="greater").pvalue)


@dataclass(frozen=True)
class CellChange:
    """Before/after of one cell.

    Attributes
    ----------
    row, col : int
        The cell.
    n_before, failures_before, n_after, failures_after : int
        Counts in each run.
    p_value : float
        One-sided Fisher exact p-value of a rise.
    p_holm : float
        Holm-adjusted p-value over all cells.
    regression : bool
        ``p_holm <= alpha``.
    """

    row: int
    col: int
    n_before: int
    failures_before: int
    n_after: int
    failures_after: int
    p_value: float
    p_holm: float
    regression: bool

    @property
    def fr_before(self) -> float | None:
        """Failure rate before."""
        return self.failures_before / self.n_before if self.n_before else None

    @property
    def fr_after(self) -> float | None:
        """Failure rate after."""
        return self.failures_after / self.n_after if self.n_after else None


def compare_cells(before: RunSummary, after: RunSummary, alpha: float = 0.05) -> list[CellChange]:
    """Per-cell Fisher exact test of a rise, Holm-adjusted over the cells, row-major."""
    check_compatible(after, before)
    cells = [(r, c) for r in range(before.grid) for c in range(before.grid)]
    raw = [
        rise_p_value(
            int(before.failures[r, c]),
            int(before.n[r, c]),
            int(after.failures[r, c]),
            int(after.n[r, c]),
        )
        for r, c in cells
    ]
    adjusted = holm(raw)
    return [
        CellChange(
            row=r,
            col=c,
            n_before=int(before.n[r, c]),
            failures_before=int(before.failures[r, c]),
            n_after=int(after.n[r, c]),
            failures_after=int(after.failures[r, c]),
            p_value=p,
            p_holm=q,
            regression=q <= alpha,
        )
        for (r, c), p, q in zip(cells, raw, adjusted, strict=True)
    ]


@dataclass(frozen=True)
class RegionStatus:
    """A region of the current run and how it relates to the baseline.

    Attributes
    ----------
    cells : tuple of (row, col)
        Cells of the region (current run's, or the baseline's for a known region).
    bounds : tuple of float
        World bounds.
    status : str
        ``"new"`` (overlaps no baseline region), ``"known"`` (overlaps one and is still there),
        ``"gone"`` (a baseline region this run no longer selects), ``"rise"`` (known region
        whose failure rate rose significantly).
    p_value : float or None
        For known regions: one-sided Fisher p-value of a rise inside the baseline region.
    """

    cells: tuple[tuple[int, int], ...]
    bounds: tuple[float, float, float, float]
    status: str
    p_value: float | None = None


@dataclass(frozen=True)
class BaselineGate:
    """Outcome of gating a run against a baseline.

    Attributes
    ----------
    regions : tuple of RegionStatus
        New, known, risen and gone regions.
    reasons : tuple of str
        Why the gate failed (empty when it passed).
    """

    regions: tuple[RegionStatus, ...]
    reasons: tuple[str, ...]

    @property
    def passed(self) -> bool:
        """True when no new blind spot and no significant rise were found."""
        return not self.reasons


def _cells_text(cells: Sequence[tuple[int, int]]) -> str:
    return " ".join(f"r{r}c{c}" for r, c in sorted(cells))


def gate_against_baseline(
    current: RunSummary, baseline: RunSummary, alpha: float = 0.05
) -> BaselineGate:
    """Fail only on a new blind spot or a significant rise inside a known one.

    A current region is *new* if it shares no cell with any baseline region and the current
    scan is significant (``scan_p <= alpha``, when computed). For every baseline
    region, failures inside its cells are compared between the runs (one-sided Fisher exact,
    Holm-adjusted over the baseline regions); a significant rise fails the gate.
    """
    check_compatible(current, baseline)
    statuses: list[RegionStatus] = []
    reasons: list[str] = []
    known_cells = frozenset().union(*baseline.regions) if baseline.regions else frozenset()
    significant = current.scan_p is None or current.scan_p <= alpha
    for cells, bounds in zip(current.regions, current.region_bounds, strict=True):
        if cells & known_cells or not significant:
            continue
        statuses.append(RegionStatus(tuple(sorted(cells)), bounds, "new"))
        x0, x1, y0, y1 = bounds
        reasons.append(
            f"new blind spot: cells {_cells_text(list(cells))}, x [{x0:.3f}, {x1:.3f}] "
            f"y [{y0:.3f}, {y1:.3f}] (no baseline region overlaps it)"
        )
    raw: list[float] = []
    for cells in baseline.regions:
        mask = np.zeros((baseline.grid, baseline.grid), dtype=bool)
        for r, c in cells:
            mask[r, c] = True
        raw.append(
            rise_p_value(
                int(baseline.failures[mask].sum()),
                int(baseline.n[mask].sum()),
                int(current.failures[mask].sum()),
                int(current.n[mask].sum()),
            )
        )
    adjusted = holm(raw) if raw else []
    current_cells = frozenset().union(*current.regions) if current.regions else frozenset()
    for cells, bounds, p in zip(baseline.regions, baseline.region_bounds, adjusted, strict=True):
        if p <= alpha:
            status = "rise"
            reasons.append(
                "failure rose significantly inside the known blind spot "
                f"{_cells_text(list(cells))} (Fisher exact, Holm p = {p:.3g} <= {alpha:g})"
            )
        elif cells & current_cells:
            status = "known"
        else:
            status = "gone"
        statuses.append(RegionStatus(tuple(sorted(cells)), bounds, status, p))
    return BaselineGate(tuple(statuses), tuple(reasons))


@dataclass(frozen=True)
class FailExpression:
    """A ``--pbs-compare-fail`` threshold such as ``fr:+0.05`` or ``region_llr:+20%``.

    Attributes
    ----------
    field : str
        ``fr``, ``region_llr`` or ``scan_p``... any numeric top-level report field.
    amount : float
        Allowed increase (absolute, or a fraction when ``relative``).
    relative : bool
        Whether ``amount`` is a fraction of the stored value.
    text : str
        The expression as given.
    """

    field: str
    amount: float
    relative: bool
    text: str

    @classmethod
    def parse(cls, text: str, where: str = "--pbs-compare-fail") -> FailExpression:
        """Parse ``FIELD:+AMOUNT`` or ``FIELD:+PERCENT%``."""
        match = re.fullmatch(r"\s*([a-z_]+)\s*:\s*\+?([0-9]*\.?[0-9]+)\s*(%?)\s*", text)
        if not match:
            raise PbsInputError(
                f"invalid expression {text!r} from {where}: expected FIELD:+AMOUNT or "
                "FIELD:+PERCENT% (e.g. fr:+0.05, region_llr:+20%)"
            )
        field, amount, percent = match.groups()
        if field not in ("fr", "region_llr", "morans_i"):
            raise PbsInputError(
                f"invalid field {field!r} in {text!r} from {where}: use fr, region_llr or morans_i"
            )
        value = float(amount) / 100 if percent else float(amount)
        return cls(field, value, bool(percent), text)

    def fails(self, before: Mapping[str, Any], after: Mapping[str, Any]) -> str | None:
        """A message when ``after[field]`` rose above the allowance over ``before``."""
        old, new = before.get(self.field), after.get(self.field)
        if old is None or new is None or not (math.isfinite(old) and math.isfinite(new)):
            return None
        allowed = old + (abs(old) * self.amount if self.relative else self.amount)
        if new > allowed:
            return (
                f"{self.field} rose from {old:.4g} to {new:.4g} (allowed up to {allowed:.4g} by "
                f"{self.text})"
            )
        return None
