"""What a comparison reads from a report: :class:`RunSummary`, compatibility and pairing.

Works on report dicts (the report JSON schema of docs/method.md §6), so that a baseline from
any earlier run, any seed, any machine, can be compared with the current one, as long as grid
and workspace match. Two runs with the same run seed place the distractor at the same
positions with the same rollout seeds, so their outcomes are *paired* (:func:`pair_runs`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pytest_pbs.errors import PbsInputError

#: Workspaces whose bounds differ by less than this (metres) are the same workspace.
_WORKSPACE_TOLERANCE = 1e-9
#: Share of each run's rollouts that must find a partner (same cell, same seed) to pair.
PAIRING_SHARE = 0.9

Cell = tuple[int, int]


@dataclass(frozen=True)
class _Cells:
    n: np.ndarray
    failures: np.ndarray
    outcomes: dict[Cell, dict[int, bool]] | None


def _read_cells(report: Mapping[str, Any], grid: int) -> _Cells:
    n = np.zeros((grid, grid), dtype=np.int64)
    failures = np.zeros((grid, grid), dtype=np.int64)
    outcomes: dict[Cell, dict[int, bool]] | None = {}
    for cell in report["cells"]:
        r, c = int(cell["row"]), int(cell["col"])
        if not (0 <= r < grid and 0 <= c < grid):
            raise ValueError(f"cell ({r}, {c}) lies outside the {grid}x{grid} grid")
        n[r, c] = int(cell["n"])
        failures[r, c] = int(cell["failures"])
        pairs = cell.get("outcomes")
        if outcomes is not None and pairs and int(cell["n"]) > 0:
            outcomes[(r, c)] = {int(seed): bool(failed) for seed, failed in pairs}
        elif int(cell["n"]) > 0:
            outcomes = None
    return _Cells(n, failures, outcomes or None)


def _read_windows(scan: Mapping[str, Any]) -> tuple[frozenset[Cell], ...]:
    return tuple(
        frozenset(
            (int(w["row"]) + dr, int(w["col"]) + dc)
            for dr in range(int(w["height"]))
            for dc in range(int(w["width"]))
        )
        for w in scan.get("windows") or []
    )


def _optional(value: Any, kind: type) -> Any:
    return None if value is None else kind(value)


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
    run_seed : int or None
        The run seed (``seed``).
    windows : tuple of frozenset of (row, col)
        Cells of the scan's accepted windows (``scan.windows``).
    permutations, max_window : int or None
        The scan's ``R`` and ``W``, when it ran.
    outcomes : dict or None
        ``{(row, col): {rollout seed: failed}}`` from the cells' ``outcomes``; ``None`` when
        the report carries none.
    """

    source: str
    grid: int
    workspace: tuple[float, float, float, float]
    n: np.ndarray
    failures: np.ndarray
    regions: tuple[frozenset[Cell], ...]
    region_bounds: tuple[tuple[float, float, float, float], ...]
    fr: float | None
    region_llr: float
    scan_p: float | None
    scene: str | None
    run_seed: int | None = None
    windows: tuple[frozenset[Cell], ...] = ()
    permutations: int | None = None
    max_window: int | None = None
    outcomes: dict[Cell, dict[int, bool]] | None = field(default=None, repr=False)

    @classmethod
    def from_report(cls, report: Mapping[str, Any], source: str) -> RunSummary:
        """Validate a report dict; errors name ``source`` and the offending field."""
        try:
            return cls._parse(report, source)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise PbsInputError(
                f"{source}: not a pytest-pbs report ({type(exc).__name__}: {exc}); expected the "
                "report JSON schema with grid, workspace, cells and regions"
            ) from None

    @classmethod
    def _parse(cls, report: Mapping[str, Any], source: str) -> RunSummary:
        grid = int(report["grid"])
        workspace = [float(v) for v in report["workspace"]]
        if len(workspace) != 4:
            raise ValueError("workspace needs 4 numbers")
        x0, x1, y0, y1 = workspace
        cells = _read_cells(report, grid)
        regions = tuple(
            frozenset((int(rc[0]), int(rc[1])) for rc in region["cells"])
            for region in report["regions"]
        )
        bounds = []
        for region in report["regions"]:
            b0, b1, b2, b3 = (float(v) for v in region["bounds"])  # ValueError unless 4
            bounds.append((b0, b1, b2, b3))
        scan = report.get("scan") or {}
        return cls(
            source=source,
            grid=grid,
            workspace=(x0, x1, y0, y1),
            n=cells.n,
            failures=cells.failures,
            regions=regions,
            region_bounds=tuple(bounds),
            fr=_optional(report.get("fr"), float),
            region_llr=float(report.get("region_llr", 0.0)),
            scan_p=_optional(report.get("scan_p"), float),
            scene=report.get("scene"),
            run_seed=_optional(report.get("seed"), int),
            windows=_read_windows(scan),
            permutations=int(scan["permutations"]) if scan.get("permutations") else None,
            max_window=int(scan["max_window"]) if scan.get("max_window") else None,
            outcomes=cells.outcomes,
        )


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


@dataclass(frozen=True)
class Pairing:
    """Per-cell discordant pairs of two runs with the same run seed.

    Attributes
    ----------
    worse, better, pairs : numpy.ndarray
        ``N x N`` pairs failing only after, failing only before, and all matched pairs.
    """

    worse: np.ndarray
    better: np.ndarray
    pairs: np.ndarray


def pair_runs(before: RunSummary, after: RunSummary) -> Pairing | None:
    """Match rollouts by (cell, seed) when both runs have the same run seed; ``None`` when they
    cannot be paired (other run seed, no per-rollout outcomes, or fewer than ``PAIRING_SHARE``
    of either run's rollouts matched)."""
    if (
        before.run_seed is None
        or before.run_seed != after.run_seed
        or before.outcomes is None
        or after.outcomes is None
    ):
        return None
    shape = (before.grid, before.grid)
    worse, better, pairs = (np.zeros(shape, dtype=np.int64) for _ in range(3))
    for cell, outcomes in before.outcomes.items():
        partner = after.outcomes.get(cell, {})
        for seed, failed in outcomes.items():
            if seed in partner:
                pairs[cell] += 1
                worse[cell] += int(partner[seed] and not failed)
                better[cell] += int(failed and not partner[seed])
    matched = int(pairs.sum())
    if matched < PAIRING_SHARE * max(int(before.n.sum()), int(after.n.sum()), 1):
        return None
    return Pairing(worse, better, pairs)
