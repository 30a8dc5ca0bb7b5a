"""From rollout records to the statistics of one PBS run (docs/method.md §3)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.stats.intervals import wilson_interval
from pytest_pbs.core.stats.llr import cell_llr, set_llr
from pytest_pbs.core.stats.moran import morans_i
from pytest_pbs.core.stats.regions import connected_regions
from pytest_pbs.core.stats.selection import (
    ScanResult,
    SelectionRule,
    select_kneedle,
    select_top_m,
    window_scan,
)
from pytest_pbs.core.workspace import Grid

#: Second entropy word of the permutation stream, so permutations never share a stream with
#: the positions (whose seed sequences have four words).
PERMUTATION_STREAM = 0x5CA7


def permutation_rng(seed: int) -> np.random.Generator:
    """The generator of the scan's label permutations for a run seeded ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([seed, PERMUTATION_STREAM]))


@dataclass(frozen=True)
class CellStats:
    """Per-cell counts and scores.

    Attributes
    ----------
    row, col : int
        The cell (row 0 = smallest y).
    bounds : tuple of float
        World bounds ``(xmin, xmax, ymin, ymax)``.
    n : int
        Rollouts with an outcome (error outcomes excluded).
    failures : int
        Failed rollouts among ``n``.
    n_errors : int
        Error outcomes (not in ``n``).
    fr : float or None
        ``failures / n``; ``None`` when ``n == 0``.
    wilson : tuple of float or None
        Wilson 95% interval of ``fr``.
    llr : float
        Cell score ``LLR({cell})``.
    selected : bool
        Whether the selection rule picked the cell.
    region : int or None
        Id of the region holding the cell, if selected.
    feasible : bool
        False when the scene admits no distractor placement in the cell.
    """

    row: int
    col: int
    bounds: tuple[float, float, float, float]
    n: int
    failures: int
    n_errors: int
    fr: float | None
    wilson: tuple[float, float] | None
    llr: float
    selected: bool
    region: int | None
    feasible: bool


@dataclass(frozen=True)
class Region:
    """One positional blind spot: an edge-connected component of selected cells.

    Attributes
    ----------
    id : int
        1-based, in descending LLR.
    cells : tuple of (row, col)
        Cells of the region, row-major.
    bounds : tuple of float
        World bounding box ``(xmin, xmax, ymin, ymax)`` of the cells.
    llr : float
        ``LLR(region)`` against the rest of the workspace.
    p_in, p_out : float
        Failure rate inside the region and outside it.
    n_in, failures_in : int
        Rollouts and failures inside.
    """

    id: int
    cells: tuple[tuple[int, int], ...]
    bounds: tuple[float, float, float, float]
    llr: float
    p_in: float
    p_out: float
    n_in: int
    failures_in: int


@dataclass(frozen=True)
class Analysis:
    """Statistics of one PBS run.

    Attributes
    ----------
    grid : Grid
        Search grid and workspace.
    n_rollouts : int
        Rollouts with an outcome (error outcomes excluded).
    failures : int
        Failed rollouts.
    n_errors : int
        Error outcomes.
    fr : float or None
        Overall failure rate; ``None`` without rollouts.
    morans_i : float or None
        Global Moran's I of the cell LLRs (binary rook weights); ``None`` when undefined.
    region_llr : float
        ``LLR(union of selected cells)``.
    selection : SelectionRule
        The rule that selected the cells.
    scan : ScanResult or None
        The window scan; ``None`` when no permutations were run.
    cells : tuple of CellStats
        Every cell, row-major.
    regions : tuple of Region
        The blind spots, in descending LLR.
    seed : int
        Run seed (it seeds the permutations).
    note : str or None
        Anything the reader must know (e.g. Kneedle found no knee).
    """

    grid: Grid
    n_rollouts: int
    failures: int
    n_errors: int
    fr: float | None
    morans_i: float | None
    region_llr: float
    selection: SelectionRule
    scan: ScanResult | None
    cells: tuple[CellStats, ...]
    regions: tuple[Region, ...]
    seed: int
    note: str | None

    @property
    def scan_p(self) -> float | None:
        """The scan p-value, ``None`` when not computed."""
        return None if self.scan is None else self.scan.p_value

    def cell(self, row: int, col: int) -> CellStats:
        """The statistics of cell ``(row, col)``."""
        return self.cells[row * self.grid.n + col]


def analyze(
    records: Iterable[RolloutRecord],
    grid: Grid,
    *,
    select: SelectionRule | str = "significant",
    max_window: int = 3,
    alpha: float = 0.05,
    permutations: int = 999,
    seed: int = 0,
    infeasible_cells: Sequence[tuple[int, int]] = (),
) -> Analysis:
    """Compute every statistic of docs/method.md §3 for one run.

    Parameters
    ----------
    records
        Rollout records; each is assigned to a cell by its ``(x, y)`` with the grid's cell
        convention. Error outcomes are counted apart.
    grid
        Search grid.
    select
        Selection rule (``top:M``, ``kneedle``, ``significant``, ``mixture``).
    max_window
        Largest window side of the scan.
    alpha
        Family-wise error level of the scan.
    permutations
        Label permutations of the scan; 0 skips it (``scan`` is ``None``).
    seed
        Run seed; seeds the permutations through :func:`permutation_rng`.
    infeasible_cells
        Cells the scene admits no placement in (reported with ``feasible=False``).
    """
    rule = SelectionRule.parse(select)
    n = grid.n
    all_records = list(records)
    valid = [r for r in all_records if not r.is_error]
    errors = [r for r in all_records if r.is_error]

    flat_index = np.array([_flat(grid, r) for r in valid], dtype=np.int64).reshape(-1)
    labels = np.array([r.failed for r in valid], dtype=bool).reshape(-1)
    # Canonical order, so the permutations (hence p-values) do not depend on record order.
    if valid:
        xs = np.array([r.x for r in valid])
        ys = np.array([r.y for r in valid])
        order = np.lexsort((labels, ys, xs, flat_index))
        flat_index, labels = flat_index[order], labels[order]

    counts = np.bincount(flat_index, minlength=n * n).astype(np.int64)
    fails = np.bincount(flat_index, weights=labels.astype(np.float64), minlength=n * n).astype(
        np.int64
    )
    error_counts = np.bincount(
        np.array([_flat(grid, r) for r in errors], dtype=np.int64).reshape(-1), minlength=n * n
    )
    llr = cell_llr(fails, counts).reshape(n, n)

    scan: ScanResult | None = None
    if permutations > 0:
        scan = window_scan(
            flat_index,
            labels,
            n,
            max_window=max_window,
            permutations=permutations,
            alpha=alpha,
            rng=permutation_rng(seed),
        )

    note: str | None = None
    if rule.kind == "top":
        assert rule.m is not None
        selected = select_top_m(llr, rule.m)
    elif rule.kind == "kneedle":
        kneedle = select_kneedle(llr)
        selected, note = kneedle.selected, kneedle.note
    else:
        if scan is None:
            scan = window_scan(
                flat_index,
                labels,
                n,
                max_window=max_window,
                permutations=0,
                alpha=alpha,
                rng=permutation_rng(seed),
            )
            note = f"selection '{rule}' without permutations selects nothing"
        if rule.kind == "significant":
            selected = scan.selected
        else:
            from pytest_pbs.core.search.mixture import fit_mixture

            fit = fit_mixture(counts.reshape(n, n), fails.reshape(n, n))
            gated = scan.permutations > 0 and scan.p_value <= alpha
            if fit is not None and gated:
                selected = np.asarray(fit.posterior > 0.5)
            else:
                selected = np.zeros((n, n), dtype=bool)

    counts_grid = counts.reshape(n, n)
    fails_grid = fails.reshape(n, n)
    total_n, total_c = int(counts.sum()), int(fails.sum())
    regions: list[Region] = []
    for cells in connected_regions(selected):
        mask = np.zeros((n, n), dtype=bool)
        for r, c in cells:
            mask[r, c] = True
        n_in, c_in = int(counts_grid[mask].sum()), int(fails_grid[mask].sum())
        n_out, c_out = total_n - n_in, total_c - c_in
        bounds = [grid.cell_bounds(r, c) for r, c in cells]
        regions.append(
            Region(
                id=0,
                cells=tuple(cells),
                bounds=(
                    min(b[0] for b in bounds),
                    max(b[1] for b in bounds),
                    min(b[2] for b in bounds),
                    max(b[3] for b in bounds),
                ),
                llr=set_llr(mask, fails_grid, counts_grid),
                p_in=c_in / n_in if n_in else 0.0,
                p_out=c_out / n_out if n_out else 0.0,
                n_in=n_in,
                failures_in=c_in,
            )
        )
    regions.sort(key=lambda region: (-region.llr, region.cells[0]))
    regions = [
        Region(i + 1, g.cells, g.bounds, g.llr, g.p_in, g.p_out, g.n_in, g.failures_in)
        for i, g in enumerate(regions)
    ]
    region_of = {cell: region.id for region in regions for cell in region.cells}

    infeasible = set(infeasible_cells)
    cell_stats = tuple(
        CellStats(
            row=r,
            col=c,
            bounds=grid.cell_bounds(r, c),
            n=int(counts_grid[r, c]),
            failures=int(fails_grid[r, c]),
            n_errors=int(error_counts[r * n + c]),
            fr=float(fails_grid[r, c] / counts_grid[r, c]) if counts_grid[r, c] else None,
            wilson=wilson_interval(int(fails_grid[r, c]), int(counts_grid[r, c])),
            llr=float(llr[r, c]),
            selected=bool(selected[r, c]),
            region=region_of.get((r, c)),
            feasible=(r, c) not in infeasible,
        )
        for r, c in grid.cells()
    )
    return Analysis(
        grid=grid,
        n_rollouts=total_n,
        failures=total_c,
        n_errors=len(errors),
        fr=total_c / total_n if total_n else None,
        morans_i=morans_i(llr),
        region_llr=set_llr(selected, fails_grid, counts_grid),
        selection=rule,
        scan=scan,
        cells=cell_stats,
        regions=tuple(regions),
        seed=seed,
        note=note,
    )


def _flat(grid: Grid, record: RolloutRecord) -> int:
    row, col = grid.cell_of(record.x, record.y)
    return row * grid.n + col
