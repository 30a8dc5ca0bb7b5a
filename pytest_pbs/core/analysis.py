"""From rollout records to the statistics of one PBS run (docs/method.md §3)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.stats.intervals import wilson_interval
from pytest_pbs.core.stats.llr import cell_llr, set_llr
from pytest_pbs.core.stats.moran import MoranTest, moran_test, morans_i
from pytest_pbs.core.stats.power import PowerFigures, power_figures
from pytest_pbs.core.stats.regions import connected_regions
from pytest_pbs.core.stats.selection import (
    ScanResult,
    SelectionRule,
    scan_counts,
    select_kneedle,
    select_top_m,
)
from pytest_pbs.core.workspace import Grid

#: Second entropy word of the permutation stream, so permutations never share a stream with
#: the positions (whose seed sequences have four words).
PERMUTATION_STREAM = 0x5CA7
#: Second entropy word of the Moran's I permutation stream.
MORAN_STREAM = 0x303A
#: Second entropy word of the subset scan's permutation stream (``--pbs-select subset``).
SUBSET_STREAM = 0x5B5E
#: Runs with more rollouts than this carry no per-rollout outcomes in the report (pairing).
MAX_PAIRED_ROLLOUTS = 200_000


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
    outcomes : tuple of (int, bool)
        ``(rollout seed, failed)`` of every rollout of the cell, by seed, when every rollout
        of the run has a seed (and the run has at most ``MAX_PAIRED_ROLLOUTS``); empty
        otherwise. Two runs with the same run seed pair their rollouts by it.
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
    outcomes: tuple[tuple[int, bool], ...] = ()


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
        Global Moran's I of the cell LLRs (binary rook weights among the cells with rollouts
        and a feasible placement); ``None`` when undefined.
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
    morans_p : float or None
        esda's folded ``p_sim`` of Moran's I (the smaller tail, so about two-sided), when
        computed; kept for old readers.
    power : PowerFigures or None
        Smallest detectable rises and the run's status (``ok``, ``underpowered``,
        ``inconclusive``); ``None`` without rollouts.
    morans_p_clustering : float or None
        One-sided permutation p-value of clustering, ``(1 + #{I* >= I}) / (R + 1)``.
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
    morans_p: float | None = None
    power: PowerFigures | None = None
    morans_p_clustering: float | None = None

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

    # Per-cell counts are all the statistics need, so record order cannot matter.
    flat_index = _flat_cells(grid, [r.x for r in valid], [r.y for r in valid])
    labels = np.fromiter((r.failed for r in valid), dtype=bool, count=len(valid))
    counts_grid = np.bincount(flat_index, minlength=n * n).astype(np.int64).reshape(n, n)
    fails_grid = np.bincount(flat_index[labels], minlength=n * n).astype(np.int64).reshape(n, n)
    error_counts = np.bincount(
        _flat_cells(grid, [r.x for r in errors], [r.y for r in errors]), minlength=n * n
    ).reshape(n, n)
    llr = cell_llr(fails_grid.ravel(), counts_grid.ravel()).reshape(n, n)

    scan = _scan(rule, counts_grid, fails_grid, max_window, permutations, alpha, seed)
    selected, note = _select(rule, llr, counts_grid, fails_grid, scan, seed, alpha)
    regions = _regions(grid, selected, counts_grid, fails_grid)
    outcomes = _outcomes_by_cell(valid, flat_index, n)
    tables = (counts_grid, fails_grid, error_counts, llr, selected)
    cell_stats = _cell_table(grid, *tables, regions, set(infeasible_cells), outcomes)
    moran, moran_i = _moran(llr, counts_grid > 0, infeasible_cells, permutations, seed)
    total_n, total_c = int(counts_grid.sum()), int(fails_grid.sum())
    return Analysis(
        grid=grid,
        n_rollouts=total_n,
        failures=total_c,
        n_errors=len(errors),
        fr=total_c / total_n if total_n else None,
        morans_i=moran_i,
        region_llr=set_llr(selected, fails_grid, counts_grid),
        selection=rule,
        scan=scan,
        cells=cell_stats,
        regions=regions,
        seed=seed,
        note=note,
        morans_p=None if moran is None else moran.p_value,
        morans_p_clustering=None if moran is None else moran.p_clustering,
        power=power_figures(
            counts_grid,
            fails_grid,
            scan.critical_llr if scan is not None else float("inf"),
            scan.max_window if scan is not None else 3,
        ),
    )


def _moran(
    llr: np.ndarray,
    used: np.ndarray,
    infeasible: Sequence[tuple[int, int]],
    permutations: int,
    seed: int,
) -> tuple[MoranTest | None, float | None]:
    """Moran's I of the cell LLRs over the used, feasible cells, with its permutation test
    when ``permutations > 0``."""
    n = llr.shape[0]
    used = used.copy()
    for r, c in infeasible:
        if 0 <= r < n and 0 <= c < n:
            used[r, c] = False
    moran = moran_test(
        llr,
        used,
        permutations=permutations,
        rng=np.random.default_rng(np.random.SeedSequence([seed, MORAN_STREAM])),
    )
    return moran, moran.i if moran is not None else morans_i(llr, used)


def _cell_table(
    grid: Grid,
    counts: np.ndarray,
    failures: np.ndarray,
    errors: np.ndarray,
    llr: np.ndarray,
    selected: np.ndarray,
    regions: tuple[Region, ...],
    infeasible: set[tuple[int, int]],
    outcomes: dict[int, tuple[tuple[int, bool], ...]],
) -> tuple[CellStats, ...]:
    """One :class:`CellStats` per cell, row-major."""
    region_of = {cell: region.id for region in regions for cell in region.cells}
    n = grid.n
    return tuple(
        CellStats(
            row=r,
            col=c,
            bounds=grid.cell_bounds(r, c),
            n=int(counts[r, c]),
            failures=int(failures[r, c]),
            n_errors=int(errors[r, c]),
            fr=float(failures[r, c] / counts[r, c]) if counts[r, c] else None,
            wilson=wilson_interval(int(failures[r, c]), int(counts[r, c])),
            llr=float(llr[r, c]),
            selected=bool(selected[r, c]),
            region=region_of.get((r, c)),
            feasible=(r, c) not in infeasible,
            outcomes=outcomes.get(r * n + c, ()),
        )
        for r, c in grid.cells()
    )


def _scan(
    rule: SelectionRule,
    counts: np.ndarray,
    failures: np.ndarray,
    max_window: int,
    permutations: int,
    alpha: float,
    seed: int,
) -> ScanResult | None:
    """The window scan, when asked for (``permutations > 0``) or when the rule needs it."""
    if permutations <= 0 and rule.kind not in ("significant", "mixture", "subset", "margin"):
        return None
    return scan_counts(
        counts,
        failures,
        max_window=max_window,
        permutations=max(permutations, 0),
        alpha=alpha,
        rng=permutation_rng(seed),
    )


def _select(
    rule: SelectionRule,
    llr: np.ndarray,
    counts: np.ndarray,
    failures: np.ndarray,
    scan: ScanResult | None,
    seed: int,
    alpha: float,
) -> tuple[np.ndarray, str | None]:
    """The cells ``rule`` selects (an ``N x N`` bool mask) and a note for the reader."""
    if rule.kind == "top":
        assert rule.m is not None
        return select_top_m(llr, rule.m), None
    if rule.kind == "kneedle":
        kneedle = select_kneedle(llr)
        return kneedle.selected, kneedle.note
    assert scan is not None
    note = None
    if scan.permutations == 0:
        note = f"selection '{rule}' without permutations selects nothing"
    if rule.kind == "significant":
        return scan.selected, note
    if rule.kind in ("subset", "margin"):
        selected, extra = _shape_selection(rule, counts, failures, scan, seed, alpha)
        return selected, note or extra
    from pytest_pbs.core.search.mixture import mixture_selection

    selected, mixture_note = mixture_selection(counts, failures, scan)
    return selected, note or mixture_note


def _regions(
    grid: Grid, selected: np.ndarray, counts: np.ndarray, failures: np.ndarray
) -> tuple[Region, ...]:
    """The connected regions of ``selected``, numbered from 1 by decreasing LLR."""
    n = grid.n
    total_n, total_c = int(counts.sum()), int(failures.sum())
    regions: list[Region] = []
    for cells in connected_regions(selected):
        mask = np.zeros((n, n), dtype=bool)
        for r, c in cells:
            mask[r, c] = True
        n_in, c_in = int(counts[mask].sum()), int(failures[mask].sum())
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
                llr=set_llr(mask, failures, counts),
                p_in=c_in / n_in if n_in else 0.0,
                p_out=c_out / n_out if n_out else 0.0,
                n_in=n_in,
                failures_in=c_in,
            )
        )
    regions.sort(key=lambda region: (-region.llr, region.cells[0]))
    return tuple(
        Region(i + 1, g.cells, g.bounds, g.llr, g.p_in, g.p_out, g.n_in, g.failures_in)
        for i, g in enumerate(regions)
    )


def _shape_selection(
    rule: SelectionRule,
    counts: np.ndarray,
    failures: np.ndarray,
    scan: ScanResult,
    seed: int,
    alpha: float,
) -> tuple[np.ndarray, str | None]:
    """``subset``: the subset scan's best subset at ``alpha`` (its own permutations, stream
    :data:`SUBSET_STREAM`); ``margin:D``: the delta-region rule, gated by the window scan."""
    if rule.kind == "margin":
        from pytest_pbs.core.stats.margin import margin_selection

        assert rule.delta is not None
        gate = scan.permutations > 0 and scan.p_value <= scan.alpha
        note = None if gate else "the window scan found no blind spot: margin selects nothing"
        return margin_selection(counts, failures, rule.delta, gate=gate), note
    from pytest_pbs.core.stats.subsets import subset_scan

    result = subset_scan(
        counts,
        failures,
        permutations=scan.permutations,
        alpha=alpha,
        rng=np.random.default_rng(np.random.SeedSequence([seed, SUBSET_STREAM])),
    )
    note = f"subset scan: best subset LLR {result.llr:.3f}, p {result.p_value:.4g}"
    return result.selected, note


def _flat_cells(grid: Grid, xs: Sequence[float], ys: Sequence[float]) -> np.ndarray:
    """Flat cell index ``row * n + col`` of each point, with :meth:`Grid.cell_of`'s convention."""
    ws = grid.workspace
    x = np.asarray(xs, dtype=np.float64)
    y = np.asarray(ys, dtype=np.float64)
    col = np.clip(np.floor((x - ws.xmin) / grid.dx), 0, grid.n - 1).astype(np.int64)
    row = np.clip(np.floor((y - ws.ymin) / grid.dy), 0, grid.n - 1).astype(np.int64)
    return np.asarray(row * grid.n + col, dtype=np.int64).reshape(-1)


def _outcomes_by_cell(
    valid: Sequence[RolloutRecord], flat_index: np.ndarray, n: int
) -> dict[int, tuple[tuple[int, bool], ...]]:
    """``(seed, failed)`` per cell, by seed, when every record has a seed (else nothing)."""
    if not valid or len(valid) > MAX_PAIRED_ROLLOUTS or any(r.seed is None for r in valid):
        return {}
    by_cell: dict[int, list[tuple[int, bool]]] = {}
    for record, cell in zip(valid, flat_index.tolist(), strict=True):
        assert record.seed is not None
        by_cell.setdefault(cell, []).append((int(record.seed), bool(record.failed)))
    return {cell: tuple(sorted(items)) for cell, items in by_cell.items()}
