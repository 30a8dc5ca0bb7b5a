"""The search-strategy protocol and the machinery every strategy shares (docs/method.md §4).

A strategy spends a rollout budget ``Q`` on the cells of an ``N x N`` grid in a fixed number of
*stages*. Stage ``s`` sees the per-cell rollout and failure counts of stages ``0 .. s-1`` and
returns how many new rollouts each cell gets (:meth:`SearchStrategy.stage_counts`, the
array-level method). Both users of a strategy go through that one method:

- the plugin calls :meth:`SearchStrategy.allocate`, which turns the counts into seeded
  :class:`~pytest_pbs.core.seeding.Position` objects with
  :func:`~pytest_pbs.core.seeding.sample_position` (``sub_run=stage``), so every position and
  rollout seed depends only on ``(run seed, cell, k, stage)``, never on worker or test order;
- ``pytest-pbs simulate`` (:mod:`pytest_pbs.core.strategy_eval`) calls
  :meth:`SearchStrategy.stage_counts` directly and draws positions in bulk.

Determinism: :meth:`stage_counts` is a pure function of its arguments; its randomness (e.g. which
cells get a remainder rollout) comes only from the ``rng`` argument, which the plugin derives
with :func:`allocation_rng` from ``(run seed, stage)``. Per-cell counts are order-free, so the
records of earlier stages may arrive in any order (e.g. from xdist workers).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.seeding import Feasibility, Position, sample_position
from pytest_pbs.core.stats.llr import cell_llr
from pytest_pbs.core.stats.selection import SelectionRule, scan_counts, select_kneedle, select_top_m
from pytest_pbs.core.workspace import Grid
from pytest_pbs.errors import PbsInputError

IntGrid = npt.NDArray[np.int64]
BoolGrid = npt.NDArray[np.bool_]

#: Second entropy word of the allocation stream (remainder draws, random cell draws).
ALLOCATION_STREAM = 0xA110C

#: Selection used when none is given: the paper's ``top:7`` (M = 7 on the 7 x 7 grid).
PAPER_SELECTION = "top:7"
#: Name of the adaptive-size selection of :mod:`pytest_pbs.core.search.mixture`.
MIXTURE_SELECTION = "mixture"


def allocation_rng(run_seed: int, stage: int) -> np.random.Generator:
    """The generator a strategy's :meth:`~SearchStrategy.stage_counts` uses at ``stage``."""
    return np.random.default_rng(np.random.SeedSequence([run_seed, ALLOCATION_STREAM, stage]))


@runtime_checkable
class SearchStrategy(Protocol):
    """How a budget of rollouts is spent over the grid, stage by stage, and how cells are picked.

    Attributes
    ----------
    name : str
        Registry name (``uniform``, ``random``, ``adaptive``, ``sequential``).
    n_stages : int
        Number of stages; stage ``s`` may depend on the outcomes of stages ``< s`` only.
    default_select : str
        Selection rule used when the caller gives none (``top:7`` for the paper's strategies).
    """

    name: str
    n_stages: int
    default_select: str

    def check_budget(self, n_cells: int, budget: int) -> None:
        """Raise :class:`PbsInputError` when ``budget`` cannot be spent on ``n_cells`` cells."""
        ...

    def stage_budgets(self, n_cells: int, budget: int) -> list[int]:
        """Rollouts of each stage (fixed in advance, summing to ``budget``)."""
        ...

    def stage_counts(
        self,
        stage: int,
        budget: int,
        counts: IntGrid,
        failures: IntGrid,
        feasible: BoolGrid,
        rng: np.random.Generator,
    ) -> IntGrid:
        """New rollouts per cell at ``stage`` (the array-level allocation).

        Parameters
        ----------
        stage
            ``0 .. n_stages - 1``.
        budget
            Total budget ``Q`` of the whole search (all stages).
        counts, failures
            ``N x N`` rollouts and failures observed in the earlier stages (error outcomes
            excluded).
        feasible
            ``N x N``: cells the scene admits a placement in; others never get rollouts.
        rng
            Source of any randomness (see :func:`allocation_rng`).

        Returns
        -------
        numpy.ndarray
            ``N x N`` non-negative integers summing to ``stage_budgets(...)[stage]``.
        """
        ...

    def allocate(
        self,
        grid: Grid,
        budget: int,
        stage: int,
        previous: Sequence[RolloutRecord],
        run_seed: int,
        feasible: Feasibility | None = None,
    ) -> list[Position]:
        """Seeded positions of ``stage``, given the records of the earlier stages."""
        ...

    def select(
        self,
        counts: IntGrid,
        failures: IntGrid,
        rule: SelectionRule | str | None = None,
        rng: np.random.Generator | None = None,
        *,
        max_window: int = 3,
        permutations: int = 999,
        alpha: float = 0.05,
    ) -> BoolGrid:
        """Boolean ``N x N`` selection from the final per-cell counts (``max_window``,
        ``permutations`` and ``alpha`` set the window scan of ``significant`` and ``mixture``)."""
        ...


def spread_evenly(total: int, feasible: BoolGrid, rng: np.random.Generator) -> IntGrid:
    """``total`` rollouts over the feasible cells, as evenly as possible.

    Every feasible cell gets ``total // n_feasible``; the remainder ``r`` goes one each to ``r``
    distinct feasible cells drawn uniformly by ``rng`` (so no region is favoured systematically).
    """
    mask = np.asarray(feasible, dtype=bool)
    out = np.zeros(mask.shape, dtype=np.int64)
    cells = np.flatnonzero(mask)
    if total <= 0 or cells.size == 0:
        return out
    base, remainder = divmod(total, cells.size)
    flat = out.ravel()
    flat[cells] = base
    if remainder:
        flat[rng.choice(cells, size=remainder, replace=False)] += 1
    return out


def spread_proportional(total: int, weights: npt.ArrayLike) -> IntGrid:
    """``total`` rollouts in proportion to non-negative ``weights`` (largest-remainder rounding).

    Remainder rollouts go to the largest fractional parts, ties by row-major index. All-zero
    weights give all zeros.
    """
    w = np.asarray(weights, dtype=np.float64)
    flat_w = w.ravel()
    out = np.zeros(flat_w.shape, dtype=np.int64)
    weight_sum = float(flat_w.sum())
    if total <= 0 or weight_sum <= 0:
        return out.reshape(w.shape)
    exact = flat_w / weight_sum * total
    out[:] = np.floor(exact).astype(np.int64)
    left = total - int(out.sum())
    if left > 0:
        order = np.argsort(-(exact - out), kind="stable")
        order = order[flat_w[order] > 0]
        out[order[:left]] += 1
    return out.reshape(w.shape)


def counts_from_records(records: Sequence[RolloutRecord], grid: Grid) -> tuple[IntGrid, IntGrid]:
    """Per-cell rollouts and failures of ``records`` (error outcomes excluded).

    Cells come from each record's ``(x, y)`` with the grid's cell convention, so the result does
    not depend on record order.
    """
    n = grid.n
    counts = np.zeros(n * n, dtype=np.int64)
    failures = np.zeros(n * n, dtype=np.int64)
    for record in records:
        if record.is_error:
            continue
        row, col = grid.cell_of(record.x, record.y)
        counts[row * n + col] += 1
        failures[row * n + col] += int(record.failed)
    return counts.reshape(n, n), failures.reshape(n, n)


def feasible_cells(grid: Grid, run_seed: int, feasible: Feasibility | None) -> BoolGrid:
    """Cells whose probe position (``k = 0``, stage 0) finds a feasible point."""
    if feasible is None:
        return np.ones((grid.n, grid.n), dtype=bool)
    mask = np.zeros((grid.n, grid.n), dtype=bool)
    for row, col in grid.cells():
        mask[row, col] = sample_position(grid, row, col, 0, run_seed, feasible) is not None
    return mask


def apply_rule(
    counts: IntGrid,
    failures: IntGrid,
    rule: SelectionRule | str,
    rng: np.random.Generator | None = None,
    *,
    max_window: int = 3,
    permutations: int = 999,
    alpha: float = 0.05,
) -> BoolGrid:
    """Apply a selection rule (``top:M``, ``kneedle``, ``significant``, ``mixture``,
    ``subset``, ``margin:D``) to per-cell counts, as :func:`~pytest_pbs.core.analysis.analyze`
    applies it to a run.

    ``significant`` runs the window scan (:func:`~pytest_pbs.core.stats.selection.scan_counts`)
    with ``max_window``, ``permutations`` and ``alpha``; ``rng`` seeds its permutations
    (``numpy.random.default_rng(0)`` when ``None``).
    """
    parsed = SelectionRule.parse(rule)
    llr = cell_llr(failures, counts)
    if parsed.kind == "top":
        assert parsed.m is not None
        return select_top_m(llr, parsed.m)
    if parsed.kind == "kneedle":
        return select_kneedle(llr).selected
    scan = scan_counts(
        counts,
        failures,
        max_window=max_window,
        permutations=permutations,
        alpha=alpha,
        rng=rng if rng is not None else np.random.default_rng(0),
    )
    if parsed.kind == "mixture":
        from pytest_pbs.core.search.mixture import mixture_selection

        return mixture_selection(counts, failures, scan)[0]
    if parsed.kind == "margin":
        from pytest_pbs.core.stats.margin import margin_selection

        assert parsed.delta is not None
        gate = scan.permutations > 0 and scan.p_value <= scan.alpha
        return margin_selection(counts, failures, parsed.delta, gate=gate)
    if parsed.kind == "subset":
        from pytest_pbs.core.stats.subsets import subset_scan

        return subset_scan(
            counts,
            failures,
            permutations=permutations,
            alpha=alpha,
            rng=rng if rng is not None else np.random.default_rng(1),
        ).selected
    return scan.selected


class StagedStrategy:
    """Shared implementation of :meth:`SearchStrategy.allocate` and ``select``.

    Subclasses define ``name``, ``n_stages``, :meth:`check_budget`, :meth:`stage_budgets` and
    :meth:`stage_counts`.
    """

    name: str = ""
    n_stages: int = 1
    default_select: str = PAPER_SELECTION

    def check_budget(self, n_cells: int, budget: int) -> None:
        """Reject budgets below one rollout."""
        _require_int(budget, "budget")
        if budget < 1:
            raise PbsInputError(f"strategy {self.name!r}: budget must be >= 1, got {budget}")

    def stage_budgets(self, n_cells: int, budget: int) -> list[int]:
        """All of the budget in stage 0 (single-stage strategies)."""
        return [budget]

    def stage_counts(
        self,
        stage: int,
        budget: int,
        counts: IntGrid,
        failures: IntGrid,
        feasible: BoolGrid,
        rng: np.random.Generator,
    ) -> IntGrid:
        """See :meth:`SearchStrategy.stage_counts`."""
        raise NotImplementedError

    def _check_stage(self, stage: int) -> None:
        if isinstance(stage, bool) or not isinstance(stage, int) or not 0 <= stage < self.n_stages:
            raise PbsInputError(
                f"strategy {self.name!r} has stages 0..{self.n_stages - 1}, got stage {stage!r}"
            )

    def allocate(
        self,
        grid: Grid,
        budget: int,
        stage: int,
        previous: Sequence[RolloutRecord],
        run_seed: int,
        feasible: Feasibility | None = None,
    ) -> list[Position]:
        """Seeded positions of ``stage`` (see :meth:`SearchStrategy.allocate`).

        Parameters
        ----------
        grid
            Search grid.
        budget
            Total budget ``Q`` of all stages.
        stage
            The stage to plan, ``0 .. n_stages - 1``.
        previous
            Records of stages ``0 .. stage - 1`` (any order; error outcomes are ignored).
        run_seed
            Run seed: positions use ``sample_position(..., k, run_seed, feasible,
            sub_run=stage)`` with ``k = 0 .. count - 1`` per cell, so stage 0 of ``uniform``
            is exactly the plugin's K positions per cell.
        feasible
            Scene feasibility test; cells whose probe point is infeasible get no rollouts.

        Returns
        -------
        list of Position
            Row-major by cell, then by ``k``. A position whose rejection sampling fails (a cell
            almost entirely infeasible) is left out, so the list can be shorter than the stage
            budget only in that case.
        """
        self._check_stage(stage)
        self.check_budget(grid.n_cells, budget)
        mask = feasible_cells(grid, run_seed, feasible)
        if not mask.any():
            raise PbsInputError("no cell of the grid admits a feasible distractor placement")
        counts, failures = counts_from_records(previous, grid)
        new = self.stage_counts(
            stage, budget, counts, failures, mask, allocation_rng(run_seed, stage)
        )
        positions: list[Position] = []
        for row, col in grid.cells():
            for k in range(int(new[row, col])):
                position = sample_position(grid, row, col, k, run_seed, feasible, sub_run=stage)
                if position is not None:
                    positions.append(position)
        return positions

    def select(
        self,
        counts: IntGrid,
        failures: IntGrid,
        rule: SelectionRule | str | None = None,
        rng: np.random.Generator | None = None,
        *,
        max_window: int = 3,
        permutations: int = 999,
        alpha: float = 0.05,
    ) -> BoolGrid:
        """Selection from final counts; ``rule=None`` uses :attr:`default_select`.

        Accepts ``top:M``, ``kneedle``, ``significant`` and ``mixture`` (see
        :func:`apply_rule`); the window scan uses ``max_window``, ``permutations``, ``alpha``.
        """
        chosen = self.default_select if rule is None else rule
        return apply_rule(
            np.asarray(counts, dtype=np.int64),
            np.asarray(failures, dtype=np.int64),
            chosen,
            rng,
            max_window=max_window,
            permutations=permutations,
            alpha=alpha,
        )


class UniformFirstStrategy(StagedStrategy):
    """A strategy whose stage 0 is uniform and whose later stages share the rest of the budget.

    Stage 0 gets ``floor(first_fraction * Q)``; the rest is split evenly over the
    ``n_stages - 1`` later stages, the leftover ``r`` rollouts one each to the first ``r`` of
    them. Subclasses set ``n_stages`` and ``first_fraction``.
    """

    first_fraction: float = 0.5

    def check_budget(self, n_cells: int, budget: int) -> None:
        """Stage 0 needs at least one rollout per cell."""
        super().check_budget(n_cells, budget)
        if math.floor(self.first_fraction * budget) < n_cells:
            need = math.ceil(n_cells / self.first_fraction)
            raise PbsInputError(
                f"strategy {self.name!r} needs a budget of at least {need} rollouts (one per "
                f"cell of N^2 = {n_cells} in its uniform first stage), got {budget}"
            )

    def stage_budgets(self, n_cells: int, budget: int) -> list[int]:
        """``[floor(first_fraction * Q), rest split evenly over the later stages]``."""
        first = math.floor(self.first_fraction * budget)
        base, leftover = divmod(budget - first, self.n_stages - 1)
        return [first] + [base + (1 if s < leftover else 0) for s in range(self.n_stages - 1)]


def _require_int(value: object, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise PbsInputError(f"{name} must be an integer, got {value!r}")
