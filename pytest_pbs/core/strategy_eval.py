"""Strategy evaluation: Monte-Carlo search on a known truth map (docs/method.md §6).

A *truth map* is an ``H x W`` array of true failure probabilities over the workspace (row 0 =
smallest y). One repeat of the simulation runs the strategy stage by stage through its
array-level :meth:`~pytest_pbs.core.search.base.SearchStrategy.stage_counts` (the same method
the plugin's positions come from), draws each rollout's position uniformly inside its search
cell, looks the position up in the truth map with the grid convention
(``col = floor((x - xmin) / (width / W))``, clipped; same for rows), draws the outcome as
``Bernoulli(truth)``, and scores the strategy's selection against the reference region
``{p >= mean(p) + delta}`` with :func:`~pytest_pbs.core.stats.metrics.localisation`.

Common random numbers: the ``k``-th rollout of a cell in repeat ``r`` takes its position and
outcome noise from a stream of its own, seeded by ``(seed, r, cell)``, whatever strategy
asked for it. Two strategies evaluated with the same seed therefore see the same rollouts
wherever they sample the same cell as often, so their per-repeat metrics are paired and the
difference of two means has a much smaller error than either mean
(:func:`paired_difference`).

Pure numpy: no per-rollout Python objects; each repeat has its own generators derived from
``(seed, repeat)``, so results do not depend on the number of repeats run before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.leaves import Partition, coarse_totals, finest_counts
from pytest_pbs.core.search.base import BoolGrid, IntGrid, SearchStrategy
from pytest_pbs.core.search.refine import RefineStrategy
from pytest_pbs.core.stats.metrics import localisation
from pytest_pbs.core.stats.selection import SelectionRule
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError

FloatArray = npt.NDArray[np.float64]

#: Second entropy word of the simulation's per-repeat streams.
SIMULATION_STREAM = 0x51A


def validate_truth(values: object, where: str = "truth map") -> FloatArray:
    """Check a truth map: a non-empty 2-D numeric array of probabilities in ``[0, 1]``.

    Raises
    ------
    PbsInputError
        Naming ``where`` and what is wrong (dimensions, dtype, NaN/inf, range).
    """
    array = np.asarray(values)
    if array.dtype.kind not in "biuf":
        raise PbsInputError(
            f"{where}: expected a numeric array of failure probabilities, got dtype {array.dtype}"
        )
    if array.ndim != 2:
        raise PbsInputError(
            f"{where}: expected a 2-D H x W array (row 0 = smallest y), got shape {array.shape}"
        )
    if array.size == 0:
        raise PbsInputError(f"{where}: the array is empty (shape {array.shape})")
    truth = array.astype(np.float64)
    if not np.isfinite(truth).all():
        bad = int((~np.isfinite(truth)).sum())
        raise PbsInputError(f"{where}: {bad} value(s) are NaN or infinite")
    if truth.min() < 0.0 or truth.max() > 1.0:
        raise PbsInputError(
            f"{where}: failure probabilities must lie in [0, 1], got values in "
            f"[{truth.min():g}, {truth.max():g}]"
        )
    return truth


def load_truth(path: str | Path) -> FloatArray:
    """Read and validate a truth map ``.npy`` file (no pickles)."""
    file = Path(path)
    try:
        values = np.load(file, allow_pickle=False)
    except FileNotFoundError:
        raise PbsInputError(f"{file}: truth map not found") from None
    except (OSError, ValueError, EOFError) as exc:
        raise PbsInputError(f"{file}: not a readable .npy array ({exc})") from None
    if not isinstance(values, np.ndarray):
        raise PbsInputError(f"{file}: expected one .npy array, got {type(values).__name__}")
    return validate_truth(values, where=str(file))


def reference_region(truth: npt.ArrayLike, delta: float) -> BoolGrid:
    """The reference blind spot ``{p >= mean(p) + delta}`` on the truth grid.

    Raises
    ------
    PbsInputError
        When ``delta`` is not finite or the region is empty.
    """
    p = np.asarray(truth, dtype=np.float64)
    if not (isinstance(delta, (int, float)) and math.isfinite(delta)):
        raise PbsInputError(f"invalid delta {delta!r}: must be a finite number")
    threshold = float(p.mean()) + float(delta)
    region = p >= threshold - 1e-12
    if not region.any():
        raise PbsInputError(
            f"the reference region {{p >= mean(p) + delta}} = {{p >= {threshold:.4g}}} is empty "
            f"(max p = {p.max():.4g}); lower --delta"
        )
    return region


class MetricSummary(TypedDict):
    """One metric over the repeats: mean, population std and standard error of the mean."""

    mean: float
    std: float
    se: float


class SimulationJson(TypedDict):
    """:meth:`SimulationResult.to_json`: the settings, each metric's summary and the
    per-repeat values."""

    strategy: str
    selection: str
    budget: int
    grid: int
    delta: float
    repeats: int
    reference_cells: int
    precision: MetricSummary
    recall: MetricSummary
    f1: MetricSummary
    iou: MetricSummary
    mean_selected_cells: float
    per_repeat: dict[str, list[float]]


@dataclass(frozen=True)
class SimulationResult:
    """Localisation metrics of one strategy over repeated simulated searches.

    Attributes
    ----------
    strategy : str
        Strategy name.
    selection : str
        Selection rule used.
    budget : int
        Rollouts per search.
    grid : int
        Search grid size N.
    delta : float
        Reference threshold offset.
    reference_cells : int
        Fine cells in the reference region.
    precision, recall, f1, iou : numpy.ndarray
        Per-repeat values.
    selected_cells : numpy.ndarray
        Per-repeat number of selected search cells.
    """

    strategy: str
    selection: str
    budget: int
    grid: int
    delta: float
    reference_cells: int
    precision: FloatArray
    recall: FloatArray
    f1: FloatArray
    iou: FloatArray
    selected_cells: npt.NDArray[np.int64]

    @property
    def repeats(self) -> int:
        """Number of repeats."""
        return int(self.f1.size)

    def summary(self) -> dict[str, MetricSummary]:
        """``{metric: {"mean": ..., "std": ..., "se": ...}}`` for precision, recall, f1, iou.

        ``std`` is the population standard deviation over the repeats (``ddof=0``); ``se`` the
        standard error of the mean, ``std(ddof=1) / sqrt(repeats)`` (0 for one repeat).
        """
        return {
            name: {
                "mean": float(values.mean()),
                "std": float(values.std()),
                "se": standard_error(values),
            }
            for name, values in self.metrics().items()
        }

    def metrics(self) -> dict[str, FloatArray]:
        """The per-repeat arrays by metric name."""
        return {
            "precision": self.precision,
            "recall": self.recall,
            "f1": self.f1,
            "iou": self.iou,
        }

    def to_json(self) -> SimulationJson:
        """JSON-serialisable summary with per-repeat values."""
        summary = self.summary()
        return {
            "strategy": self.strategy,
            "selection": self.selection,
            "budget": self.budget,
            "grid": self.grid,
            "delta": self.delta,
            "repeats": self.repeats,
            "reference_cells": self.reference_cells,
            "precision": summary["precision"],
            "recall": summary["recall"],
            "f1": summary["f1"],
            "iou": summary["iou"],
            "mean_selected_cells": float(self.selected_cells.mean()),
            "per_repeat": {
                **{name: values.tolist() for name, values in self.metrics().items()},
                "selected_cells": self.selected_cells.tolist(),
            },
        }


def standard_error(values: npt.ArrayLike) -> float:
    """Standard error of the mean, ``std(ddof=1) / sqrt(n)``; 0 for fewer than two values."""
    array = np.asarray(values, dtype=np.float64)
    if array.size < 2:
        return 0.0
    return float(array.std(ddof=1) / math.sqrt(array.size))


def paired_difference(a: npt.ArrayLike, b: npt.ArrayLike) -> dict[str, float]:
    """Mean and standard error of the per-repeat differences ``a - b`` (common random numbers)."""
    diff = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return {"mean": float(diff.mean()), "se": standard_error(diff)}


def repeat_generators(seed: int, repeat: int) -> tuple[np.random.Generator, ...]:
    """Generators (allocation, unused, unused, selection) of one repeat.

    The second and third are kept so the selection stream stays where it was; positions and
    outcomes come from :func:`cell_generators` (common random numbers).
    """
    sequences = np.random.SeedSequence([seed, SIMULATION_STREAM, repeat]).spawn(4)
    return tuple(np.random.default_rng(s) for s in sequences)


def cell_generators(seed: int, repeat: int, n_cells: int) -> list[np.random.Generator]:
    """One stream per search cell of a repeat: the ``k``-th draw of cell ``i`` is the same
    for every strategy (common random numbers)."""
    return [
        np.random.default_rng(np.random.SeedSequence([seed, SIMULATION_STREAM, repeat, 1, cell]))
        for cell in range(n_cells)
    ]


def simulate_search(
    truth: FloatArray,
    strategy: SearchStrategy,
    grid: Grid,
    budget: int,
    *,
    seed: int,
    repeat: int,
    feasible: BoolGrid | None = None,
) -> tuple[IntGrid, IntGrid]:
    """Run one simulated search; return the final per-cell rollouts and failures.

    Parameters
    ----------
    truth
        Validated ``H x W`` truth map over ``grid.workspace``.
    strategy
        The search strategy.
    grid
        Search grid.
    budget
        Total rollouts.
    seed, repeat
        The evaluation's seed and the repeat: the allocation stream is
        :func:`repeat_generators` ``[0]``, positions and outcome noise come from
        :func:`cell_generators` (common random numbers).
    feasible
        ``N x N`` feasible cells (all when ``None``).
    """
    alloc_rng = repeat_generators(seed, repeat)[0]
    cells_rng = cell_generators(seed, repeat, grid.n_cells)
    n = grid.n
    mask = np.ones((n, n), dtype=bool) if feasible is None else np.asarray(feasible, dtype=bool)
    counts = np.zeros((n, n), dtype=np.int64)
    failures = np.zeros((n, n), dtype=np.int64)
    ws = grid.workspace
    for stage in range(strategy.n_stages):
        new = strategy.stage_counts(stage, budget, counts, failures, mask, alloc_rng)
        cells = np.repeat(np.arange(n * n), new.ravel())
        if cells.size == 0:
            continue
        noise = np.concatenate(
            [
                cells_rng[int(cell)].random((int(count), 3))
                for cell, count in enumerate(new.ravel())
                if count > 0
            ]
        )
        rows, cols = np.divmod(cells, n)
        x = ws.xmin + (cols + noise[:, 0]) * grid.dx
        y = ws.ymin + (rows + noise[:, 1]) * grid.dy
        failed = noise[:, 2] < _truth_at(truth, grid.workspace, x, y)
        counts += new
        failures += (
            np.bincount(cells, weights=failed, minlength=n * n).astype(np.int64).reshape(n, n)
        )
    return counts, failures


def _truth_at(truth: FloatArray, workspace: Workspace, x: FloatArray, y: FloatArray) -> FloatArray:
    """The truth map's failure probability at each position ``(x, y)``.

    The truth cell of a position follows the grid convention on the map's own ``H x W`` grid:
    ``col = floor((x - xmin) / (width / W))``, clipped to ``0 .. W - 1`` (rows likewise).
    """
    h, w = truth.shape
    ws = workspace
    fine_col = np.clip(np.floor((x - ws.xmin) / ((ws.xmax - ws.xmin) / w)), 0, w - 1)
    fine_row = np.clip(np.floor((y - ws.ymin) / ((ws.ymax - ws.ymin) / h)), 0, h - 1)
    return truth[fine_row.astype(np.int64), fine_col.astype(np.int64)]


def simulate_refined_search(
    truth: FloatArray,
    strategy: RefineStrategy,
    grid: Grid,
    budget: int,
    *,
    seed: int,
    repeat: int,
    feasible: BoolGrid | None = None,
) -> tuple[Partition, IntGrid, IntGrid]:
    """Run one simulated search of a refining strategy (:mod:`pytest_pbs.core.search.refine`).

    Like :func:`simulate_search`, with each stage planned by
    :meth:`~pytest_pbs.core.search.refine.RefineStrategy.plan_leaves`: a leaf's rollouts take
    their position and outcome noise from the stream of the coarse cell the leaf lies in
    (common random numbers with the flat strategies wherever a cell is sampled unsplit).

    Returns
    -------
    tuple
        The last stage's partition and the rollouts and failures per finest cell
        (``N 2^depth`` a side).
    """
    alloc_rng = repeat_generators(seed, repeat)[0]
    cells_rng = cell_generators(seed, repeat, grid.n_cells)
    n = grid.n
    depth = strategy.depth
    mask = np.ones((n, n), dtype=bool) if feasible is None else np.asarray(feasible, dtype=bool)
    size = n << depth
    fine_n = np.zeros((size, size), dtype=np.int64)
    fine_c = np.zeros((size, size), dtype=np.int64)
    partition = Partition.flat(n, depth)
    for stage in range(strategy.n_stages):
        plan = strategy.plan_leaves(stage, budget, partition, fine_n, fine_c, mask, alloc_rng)
        partition = plan.partition
        xs: list[FloatArray] = []
        ys: list[FloatArray] = []
        us: list[FloatArray] = []
        for leaf, count in zip(plan.leaves, plan.counts, strict=True):
            if count <= 0:
                continue
            row, col = leaf.coarse()
            noise = cells_rng[row * n + col].random((int(count), 3))
            x0, x1, y0, y1 = leaf.bounds(grid)
            xs.append(x0 + noise[:, 0] * (x1 - x0))
            ys.append(y0 + noise[:, 1] * (y1 - y0))
            us.append(noise[:, 2])
        if not xs:
            continue
        x = np.concatenate(xs)
        y = np.concatenate(ys)
        failed = np.concatenate(us) < _truth_at(truth, grid.workspace, x, y)
        new_n, new_c = finest_counts(grid, depth, x, y, failed)
        fine_n += new_n
        fine_c += new_c
    return partition, fine_n, fine_c


class ScanOptions(TypedDict):
    """The window scan of the ``significant`` and ``mixture`` selections (docs/method.md §3)."""

    max_window: int
    permutations: int
    alpha: float


@dataclass(frozen=True)
class _Evaluation:
    """What every repeat of one :func:`simulate` shares; :meth:`selection` runs one repeat."""

    truth: FloatArray
    strategy: SearchStrategy
    grid: Grid
    budget: int
    seed: int
    select: SelectionRule | str | None
    feasible: BoolGrid | None
    scan: ScanOptions

    def result(self, reference: BoolGrid, repeats: int, delta: float) -> SimulationResult:
        """Localisation of the selection of each of ``repeats`` searches against ``reference``."""
        metrics = np.zeros((4, repeats))
        n_selected = np.zeros(repeats, dtype=np.int64)
        for repeat in range(repeats):
            picked, n_selected[repeat] = self.selection(repeat)
            score = localisation(picked, reference)
            metrics[:, repeat] = (score.precision, score.recall, score.f1, score.iou)
        return SimulationResult(
            strategy=self.strategy.name,
            selection=str(self.select) if self.select is not None else self.strategy.default_select,
            budget=self.budget,
            grid=self.grid.n,
            delta=delta,
            reference_cells=int(reference.sum()),
            precision=metrics[0],
            recall=metrics[1],
            f1=metrics[2],
            iou=metrics[3],
            selected_cells=n_selected,
        )

    def selection(self, repeat: int) -> tuple[BoolGrid, int]:
        """The selection of one simulated search (coarse, or finest for leaves) and its size
        (selected search cells, or leaves)."""
        if isinstance(self.strategy, RefineStrategy):
            return self._refined_selection(self.strategy, repeat)
        counts, failures = simulate_search(
            self.truth,
            self.strategy,
            self.grid,
            self.budget,
            seed=self.seed,
            repeat=repeat,
            feasible=self.feasible,
        )
        picked = self._select(counts, failures, repeat)
        return picked, int(picked.sum())

    def _refined_selection(self, strategy: RefineStrategy, repeat: int) -> tuple[BoolGrid, int]:
        partition, fine_n, fine_c = simulate_refined_search(
            self.truth,
            strategy,
            self.grid,
            self.budget,
            seed=self.seed,
            repeat=repeat,
            feasible=self.feasible,
        )
        if self.select not in (None, "mixture"):
            picked = self._select(*coarse_totals(fine_n, fine_c, strategy.depth), repeat)
            return picked, int(picked.sum())
        chosen = strategy.select_leaves(
            partition, fine_n, fine_c, repeat_generators(self.seed, repeat)[3], **self.scan
        )
        return chosen.finest_selection(), int(chosen.selected.sum())

    def _select(self, counts: IntGrid, failures: IntGrid, repeat: int) -> BoolGrid:
        rng = repeat_generators(self.seed, repeat)[3]
        return self.strategy.select(counts, failures, self.select, rng, **self.scan)


def simulate(
    truth: npt.ArrayLike,
    strategy: SearchStrategy,
    grid: Grid,
    *,
    budget: int,
    delta: float,
    repeats: int,
    seed: int = 0,
    select: SelectionRule | str | None = None,
    feasible: BoolGrid | None = None,
    max_window: int = 3,
    permutations: int = 999,
    alpha: float = 0.05,
) -> SimulationResult:
    """Evaluate ``strategy`` on ``truth`` over ``repeats`` independent simulated searches.

    Parameters
    ----------
    truth
        ``H x W`` true failure probabilities (validated here).
    strategy
        Search strategy (e.g. from :func:`pytest_pbs.core.search.get_strategy`).
    grid
        Search grid over the truth map's workspace.
    budget
        Rollouts per search.
    delta
        Reference region ``{p >= mean(p) + delta}``.
    repeats
        Number of independent searches (>= 1).
    seed
        Seed of the whole evaluation; repeat ``r`` uses :func:`repeat_generators` of
        ``(seed, r)``.
    select
        Selection rule (``top:M``, ``kneedle``, ``significant``, ``mixture``); ``None`` uses
        the strategy's default.
    feasible
        ``N x N`` feasible search cells (all when ``None``).
    max_window, permutations, alpha
        The window scan of ``significant`` and ``mixture``.

    Raises
    ------
    PbsInputError
        For an invalid truth map, budget, repeats or delta.
    """
    truth_map = validate_truth(truth)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise PbsInputError(f"repeats must be an integer >= 1, got {repeats!r}")
    n_feasible = grid.n_cells if feasible is None else int(np.asarray(feasible).sum())
    strategy.check_budget(n_feasible, budget)
    reference = reference_region(truth_map, delta)
    scan: ScanOptions = {"max_window": max_window, "permutations": permutations, "alpha": alpha}
    evaluation = _Evaluation(truth_map, strategy, grid, budget, seed, select, feasible, scan)
    return evaluation.result(reference, repeats, float(delta))
