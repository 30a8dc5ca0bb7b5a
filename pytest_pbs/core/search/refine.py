"""``refine``: locate the blind spot's edge below the search grid by 2 x 2 splits.

Beyond the paper (docs/method.md §4, "anything better"). A 7 x 7 search cannot draw an edge
finer than its cells, however it spends its rollouts: on the bundled policy's 14 x 14 ground
truth the best possible 7 x 7 selection reaches F1 0.866. This strategy spends its later
stages *inside* the coarse cells on the blind spot's boundary, split 2 x 2 (with ``depth=2``,
split again where the budget gives each child ``min_per_child`` rollouts), and selects at the
finest resolution it sampled. The registered ``refine`` uses ``depth=1``.

Stage 0 is a uniform search over the coarse grid. Before each later stage the two-class
binomial mixture of :func:`~pytest_pbs.core.search.mixture.fit_mixture` is fitted to the
counts of the current leaves (earlier stages' rollouts are attributed to the leaf their
position lies in, so splitting loses nothing); its two rates give the decision threshold
``t = (p0 + p1) / 2``. A leaf's *ambiguity* is the posterior probability (Jeffreys prior) that
its rate lies on the other side of ``t`` from where its counts put it. A leaf is on the
boundary when it is ambiguous (above ``AMBIGUOUS``) or when its side of ``t`` differs from a
4-neighbour's. Boundary leaves above the deepest level are split, most ambiguous first, as many
as the stage budget gives ``min_per_child`` rollouts to each child. Stage 1 gives all its
rollouts evenly to the new children; later stages give each new child ``min_per_child`` and
spread the rest over the other leaves in proportion to their ambiguity, no leaf above ``cap``
times the even share (all of it so when nothing is left to split).

Selection: nothing unless the window scan on the coarse counts is significant at ``alpha``
and the mixture's rates differ by at least ``MIN_GAP``; then the leaves whose rate, with
``smoothing`` pseudo-rollouts at the mean rate of the finest cells around the leaf, is above
``t`` and whose coarse cell lies in or beside one of the scan's accepted windows.
(Measured on the benchmark's maps: the mixture's own posterior > 1/2 over-selects on graded
maps, where one failure is strong evidence against a near-zero background. Depth 2 gave lower
F1 than depth 1 on the 14 x 14 maps, whose cells a depth-1 split already resolves: 0.897
against 0.910 on the bundled policy's map, 0.952 against 0.980 over the synthetic maps, in 20
repeats with 199 permutations.)

The partition of a stage is a pure function of the earlier stages' records, the run seed and
the budget, so every xdist worker replays the same splits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.leaves import (
    Leaf,
    LeafSelection,
    Partition,
    coarse_totals,
    finest_counts,
    level_grid,
)
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.search.base import (
    BoolGrid,
    IntGrid,
    UniformFirstStrategy,
    allocation_rng,
    feasible_cells,
    spread_evenly,
    spread_proportional,
)
from pytest_pbs.core.search.mixture import MIN_GAP, fit_mixture
from pytest_pbs.core.seeding import Feasibility, Position, sample_position
from pytest_pbs.core.stats.selection import scan_counts
from pytest_pbs.core.workspace import Grid
from pytest_pbs.errors import PbsInputError

FloatArray = npt.NDArray[np.float64]

#: Ambiguity ``min(r, 1 - r)`` above which a leaf counts as on the boundary.
AMBIGUOUS = 0.05


@dataclass(frozen=True)
class LeafPlan:
    """What one stage of ``refine`` samples.

    Attributes
    ----------
    partition : Partition
        The leaves after this stage's splits.
    leaves : list of Leaf
        Leaves that get rollouts this stage (canonical order).
    counts : numpy.ndarray
        New rollouts per entry of ``leaves``.
    """

    partition: Partition
    leaves: list[Leaf]
    counts: npt.NDArray[np.int64]


class RefineStrategy(UniformFirstStrategy):
    """Uniform stage, then stages that split the boundary's cells 2 x 2 and sample inside.

    Parameters
    ----------
    n_stages
        Stages (>= 2); stage ``s >= 1`` may split leaves of level ``< depth``.
    depth
        Deepest level (1: cells of half the side; 2: a quarter).
    first_fraction
        Share of the budget of the uniform stage 0; the rest is split evenly over the later
        stages (leftover rollouts one each to the first ones).
    min_per_child
        New rollouts each child of a split gets at least.
    cap
        Largest share of a stage without splits one leaf may take, in even shares.
    smoothing
        Pseudo-rollouts, at the mean rate of the finest cells around a leaf, added to the
        leaf's own counts when it is selected (0: the leaf's own rate alone).
    """

    name = "refine"
    default_select = "mixture"

    def __init__(
        self,
        n_stages: int = 4,
        depth: int = 1,
        first_fraction: float = 0.4,
        min_per_child: int = 4,
        cap: float = 3.0,
        smoothing: float = 4.0,
    ) -> None:
        if n_stages < 2 or depth < 1 or not 0.0 < first_fraction < 1.0 or min_per_child < 1:
            raise PbsInputError(
                "refine strategy needs n_stages >= 2, depth >= 1, 0 < first_fraction < 1 and "
                f"min_per_child >= 1, got {n_stages}, {depth}, {first_fraction}, {min_per_child}"
            )
        self.n_stages = n_stages
        self.depth = depth
        self.first_fraction = first_fraction
        self.min_per_child = min_per_child
        self.cap = cap
        self.smoothing = smoothing

    def stage_counts(
        self,
        stage: int,
        budget: int,
        counts: IntGrid,
        failures: IntGrid,
        feasible: BoolGrid,
        rng: np.random.Generator,
    ) -> IntGrid:
        """Coarse view of a stage: only stage 0 (uniform) has one; use :meth:`plan_leaves`."""
        self._check_stage(stage)
        if stage != 0:
            raise PbsInputError(
                "strategy 'refine' samples below the grid after stage 0: use plan_leaves"
            )
        mask = np.asarray(feasible, dtype=bool)
        return spread_evenly(self.stage_budgets(int(mask.sum()), budget)[0], mask, rng)

    # -- the mixed-resolution plan -------------------------------------------------------

    def plan_leaves(
        self,
        stage: int,
        budget: int,
        partition: Partition,
        fine_counts: IntGrid,
        fine_failures: IntGrid,
        feasible: BoolGrid,
        rng: np.random.Generator,
    ) -> LeafPlan:
        """Splits and rollouts of ``stage`` from the counts of the earlier stages.

        Parameters
        ----------
        stage
            ``0 .. n_stages - 1``.
        budget
            Total budget ``Q``.
        partition
            Leaves after the previous stage (:meth:`Partition.flat` for stage 0).
        fine_counts, fine_failures
            Rollouts and failures of the earlier stages per finest cell
            (``N 2^depth`` a side; error outcomes excluded).
        feasible
            ``N x N`` feasible coarse cells; leaves of other cells get nothing.
        rng
            Source of remainder draws (:func:`allocation_rng` of ``(run seed, stage)``).
        """
        self._check_stage(stage)
        mask = np.asarray(feasible, dtype=bool)
        size = self.stage_budgets(int(mask.sum()), budget)[stage]
        if stage == 0:
            return self._uniform_plan(partition.n, size, mask, rng)
        leaves, index = partition.finest_leaf_index()
        n_leaf, c_leaf = _leaf_totals(index, fine_counts, fine_failures, len(leaves))
        # every leaf was sampled when it was made: one still without rollouts is infeasible
        usable = np.array([bool(mask[leaf.coarse()]) for leaf in leaves]) & (n_leaf > 0)
        fit = fit_mixture(n_leaf, c_leaf)
        if fit is None or fit.p1 - fit.p0 < MIN_GAP:
            return self._even(partition, leaves, usable, size, rng)
        threshold = 0.5 * (fit.p0 + fit.p1)
        ambiguity = side_ambiguity(n_leaf, c_leaf, threshold)
        boundary = _label_boundary(c_leaf > threshold * n_leaf, index, len(leaves))
        chosen = self._splits(leaves, usable, ambiguity, boundary, size)
        if chosen.size:
            return self._split_plan(stage, partition, leaves, chosen, usable, ambiguity, size, rng)
        weights = np.where(usable, ambiguity, 0.0)
        if not weights.sum() > 1e-12:
            return self._even(partition, leaves, usable, size, rng)
        return LeafPlan(partition, list(leaves), capped_proportional(size, weights, self.cap))

    def _uniform_plan(
        self, n: int, size: int, feasible: BoolGrid, rng: np.random.Generator
    ) -> LeafPlan:
        """Stage 0: ``size`` rollouts spread evenly over the feasible coarse cells, unsplit."""
        coarse = spread_evenly(size, feasible, rng)
        flat = Partition.flat(n, self.depth)
        leaves = flat.leaves()
        return LeafPlan(
            flat, leaves, np.array([coarse[leaf.coarse()] for leaf in leaves], dtype=np.int64)
        )

    def _splits(
        self,
        leaves: list[Leaf],
        usable: npt.NDArray[np.bool_],
        ambiguity: FloatArray,
        boundary: npt.NDArray[np.bool_],
        size: int,
    ) -> npt.NDArray[np.int64]:
        """Indices of the boundary leaves to split, most ambiguous first, as many as ``size``
        gives ``min_per_child`` rollouts to each child (none when nothing may split)."""
        levels = np.array([leaf.level for leaf in leaves])
        candidate = usable & (levels < self.depth) & (boundary | (ambiguity > AMBIGUOUS))
        room = size // (4 * self.min_per_child)
        if not candidate.any() or room <= 0:
            return np.zeros(0, dtype=np.int64)
        order = np.flatnonzero(candidate)
        priority = ambiguity[order] + boundary[order]
        return order[np.argsort(-priority, kind="stable")][:room]

    def _split_plan(
        self,
        stage: int,
        partition: Partition,
        leaves: list[Leaf],
        chosen: npt.NDArray[np.int64],
        usable: npt.NDArray[np.bool_],
        ambiguity: FloatArray,
        size: int,
        rng: np.random.Generator,
    ) -> LeafPlan:
        """Split the ``chosen`` leaves: stage 1 gives all of ``size`` evenly to the children,
        later stages :meth:`_split_and_resolve`."""
        split = [leaves[i] for i in sorted(chosen)]
        new_partition = partition.split(split)
        children = [child for leaf in split for child in leaf.children()]
        if stage > 1:
            return self._split_and_resolve(
                new_partition, leaves, children, chosen, usable, ambiguity, size, rng
            )
        return LeafPlan(new_partition, children, _spread_over(size, len(children), rng))

    def _split_and_resolve(
        self,
        partition: Partition,
        leaves: list[Leaf],
        children: list[Leaf],
        chosen: npt.NDArray[np.int64],
        usable: npt.NDArray[np.bool_],
        ambiguity: FloatArray,
        size: int,
        rng: np.random.Generator,
    ) -> LeafPlan:
        """``min_per_child`` per new child, the rest to the unsplit leaves by ambiguity."""
        split = set(chosen.tolist())
        kept = [i for i in range(len(leaves)) if i not in split]
        give = min(size, self.min_per_child * len(children))
        weights = np.where(usable, ambiguity, 0.0)[kept]
        if weights.sum() > 1e-12:
            extra = capped_proportional(size - give, weights, self.cap)
        else:
            extra = np.zeros(len(kept), dtype=np.int64)
        counts = _spread_over(size - int(extra.sum()), len(children), rng)
        return LeafPlan(
            partition, children + [leaves[i] for i in kept], np.concatenate([counts, extra])
        )

    @staticmethod
    def _even(
        partition: Partition,
        leaves: list[Leaf],
        usable: npt.NDArray[np.bool_],
        size: int,
        rng: np.random.Generator,
    ) -> LeafPlan:
        return LeafPlan(partition, list(leaves), spread_evenly(size, usable, rng))

    def replay(
        self,
        grid: Grid,
        budget: int,
        stage: int,
        previous: Sequence[RolloutRecord],
        run_seed: int,
        feasible: BoolGrid,
    ) -> LeafPlan:
        """The plan of ``stage``, replaying the splits of stages ``1 .. stage - 1``.

        Records carry their stage (``extra["stage"]``, 0 when absent); stage ``t`` is
        planned from the records of stages ``< t`` only, as it was when it ran.
        """
        partition = Partition.flat(grid.n, self.depth)
        stages = np.array([int(r.extra.get("stage", 0)) for r in previous if not r.is_error])
        kept = [r for r in previous if not r.is_error]
        xs = np.array([r.x for r in kept], dtype=np.float64)
        ys = np.array([r.y for r in kept], dtype=np.float64)
        failed = np.array([bool(r.failed) for r in kept], dtype=bool)
        plan = LeafPlan(partition, [], np.zeros(0, dtype=np.int64))
        for t in range(stage + 1):
            before = stages < t
            counts, fails = finest_counts(grid, self.depth, xs[before], ys[before], failed[before])
            plan = self.plan_leaves(
                t, budget, partition, counts, fails, feasible, allocation_rng(run_seed, t)
            )
            partition = plan.partition
        return plan

    def allocate(
        self,
        grid: Grid,
        budget: int,
        stage: int,
        previous: Sequence[RolloutRecord],
        run_seed: int,
        feasible: Feasibility | None = None,
    ) -> list[Position]:
        """Seeded positions of ``stage``, drawn inside its leaves.

        A leaf ``(level, row, col)``'s ``j``-th position is
        ``sample_position(level grid, row, col, j, run_seed, feasible, sub_run=stage,
        level=level)``, a pure function of the run seed, the leaf and ``j``; its ``row`` and
        ``col`` are then the coarse cell's and its ``k`` counts the cell's positions of the
        stage (leaves in canonical order), so each coarse cell keeps one test item.
        """
        self._check_stage(stage)
        self.check_budget(grid.n_cells, budget)
        mask = feasible_cells(grid, run_seed, feasible)
        if not mask.any():
            raise PbsInputError("no cell of the grid admits a feasible distractor placement")
        plan = self.replay(grid, budget, stage, previous, run_seed, mask)
        positions: list[Position] = []
        next_k: dict[tuple[int, int], int] = {}
        for leaf, count in zip(plan.leaves, plan.counts, strict=True):
            sub = level_grid(grid, leaf.level)
            row, col = leaf.coarse()
            for j in range(int(count)):
                drawn = sample_position(
                    sub, leaf.row, leaf.col, j, run_seed, feasible, sub_run=stage, level=leaf.level
                )
                if drawn is None:
                    continue
                k = next_k.get((row, col), 0)
                next_k[(row, col)] = k + 1
                positions.append(Position(drawn.x, drawn.y, drawn.seed, k=k, row=row, col=col))
        positions.sort(key=lambda p: (p.row, p.col, p.k))
        return positions

    def select_records(
        self,
        grid: Grid,
        budget: int,
        records: Sequence[RolloutRecord],
        run_seed: int,
        feasible: BoolGrid,
        rng: np.random.Generator | None = None,
        *,
        max_window: int = 3,
        permutations: int = 999,
        alpha: float = 0.05,
    ) -> LeafSelection:
        """The mixed-resolution selection of a finished search from all its records.

        The last stage's partition is replayed from the records (each stage from the stages
        before it, as when it ran), then :meth:`select_leaves` runs on every record.
        """
        plan = self.replay(grid, budget, self.n_stages - 1, records, run_seed, feasible)
        kept = [r for r in records if not r.is_error]
        fine_n, fine_c = finest_counts(
            grid,
            self.depth,
            [r.x for r in kept],
            [r.y for r in kept],
            [bool(r.failed) for r in kept],
        )
        return self.select_leaves(
            plan.partition,
            fine_n,
            fine_c,
            rng,
            max_window=max_window,
            permutations=permutations,
            alpha=alpha,
        )

    def select_leaves(
        self,
        partition: Partition,
        fine_counts: IntGrid,
        fine_failures: IntGrid,
        rng: np.random.Generator | None = None,
        *,
        max_window: int = 3,
        permutations: int = 999,
        alpha: float = 0.05,
    ) -> LeafSelection:
        """The ``mixture`` selection on the leaves, gated by the coarse window scan.

        Parameters
        ----------
        partition
            The last stage's leaves.
        fine_counts, fine_failures
            All rollouts and failures per finest cell.
        rng
            Source of the scan's permutations (``numpy.random.default_rng(0)`` if ``None``).
        max_window, permutations, alpha
            The coarse window scan (docs/method.md §3) that gates the selection.
        """
        leaves, index = partition.finest_leaf_index()
        n_leaf, c_leaf = _leaf_totals(index, fine_counts, fine_failures, len(leaves))
        counts = n_leaf.astype(np.int64)
        failures = c_leaf.astype(np.int64)
        empty = np.zeros(len(leaves), dtype=bool)
        coarse_n, coarse_c = coarse_totals(fine_counts, fine_failures, partition.depth)
        scan = scan_counts(
            coarse_n,
            coarse_c,
            max_window=max_window,
            permutations=permutations,
            alpha=alpha,
            rng=rng if rng is not None else np.random.default_rng(0),
        )
        fit = fit_mixture(counts, failures)
        if (
            scan.permutations == 0
            or scan.p_value > scan.alpha
            or fit is None
            or not fit.converged
            or fit.p1 - fit.p0 < MIN_GAP
        ):
            return LeafSelection(partition, leaves, counts, failures, empty)
        near = _dilate(np.asarray(scan.selected, dtype=bool))
        in_window = np.array([bool(near[leaf.coarse()]) for leaf in leaves])
        threshold = 0.5 * (fit.p0 + fit.p1)
        rate = np.where(counts > 0, failures / np.maximum(counts, 1), threshold)
        prior = _neighbour_mean(rate, index, len(leaves))
        keep = failures + self.smoothing * prior > threshold * (counts + self.smoothing)
        selected = keep & in_window & (counts > 0)
        return LeafSelection(partition, leaves, counts, failures, selected)


def side_ambiguity(counts: npt.ArrayLike, failures: npt.ArrayLike, threshold: float) -> FloatArray:
    """Per leaf, the posterior probability that its rate lies on the other side of ``threshold``.

    ``min(P(p > t), P(p <= t))`` under the Jeffreys posterior ``Beta(c + 1/2, n - c + 1/2)``:
    1/2 for a leaf without rollouts, near 0 for one whose rate is settled.
    """
    n = np.asarray(counts, dtype=np.float64)
    c = np.asarray(failures, dtype=np.float64)
    from scipy.special import betainc  # scipy on use, not at plugin load

    below = betainc(c + 0.5, n - c + 0.5, float(np.clip(threshold, 1e-9, 1 - 1e-9)))
    return np.asarray(np.minimum(below, 1.0 - below), dtype=np.float64)


def capped_proportional(total: int, weights: npt.ArrayLike, cap: float) -> npt.NDArray[np.int64]:
    """``total`` in proportion to ``weights``, no entry above ``cap`` times the even share.

    The even share is ``total`` over the entries of positive weight; what a capped entry
    cannot take goes to the others in proportion to their weights (largest-remainder
    rounding, ties by index, as :func:`~pytest_pbs.core.search.base.spread_proportional`).
    """
    w = np.asarray(weights, dtype=np.float64).copy()
    positive = int((w > 0).sum())
    if total <= 0 or positive == 0:
        return np.zeros(w.shape, dtype=np.int64)
    limit = cap * total / positive
    share = np.zeros(w.shape)
    free = w > 0
    left = float(total)
    for _ in range(positive):
        exact = np.where(free, w / w[free].sum() * left, 0.0)
        over = free & (exact > limit)
        if not over.any():
            share += exact
            break
        share[over] = limit
        left -= limit * int(over.sum())
        free &= ~over
        if not free.any():
            break
    return spread_proportional(total, share)


def _leaf_totals(
    index: npt.NDArray[np.int64], fine_counts: IntGrid, fine_failures: IntGrid, n_leaves: int
) -> tuple[FloatArray, FloatArray]:
    """Rollouts and failures per leaf, summed over its finest cells (``index``: each finest
    cell's leaf)."""
    flat = index.ravel()
    n_leaf = np.bincount(flat, weights=np.ravel(fine_counts), minlength=n_leaves)
    c_leaf = np.bincount(flat, weights=np.ravel(fine_failures), minlength=n_leaves)
    return np.asarray(n_leaf, dtype=np.float64), np.asarray(c_leaf, dtype=np.float64)


def _spread_over(total: int, n: int, rng: np.random.Generator) -> npt.NDArray[np.int64]:
    """``total`` rollouts over ``n`` new children: ``total // n`` each, the remainder one each
    to distinct children drawn by ``rng``."""
    base, remainder = divmod(total, n)
    counts = np.full(n, base, dtype=np.int64)
    if remainder:
        counts[rng.choice(n, size=remainder, replace=False)] += 1
    return counts


def _neighbour_mean(
    values: npt.NDArray[np.float64], index: npt.NDArray[np.int64], n_leaves: int
) -> npt.NDArray[np.float64]:
    """Per leaf, the mean of ``values`` over the finest cells bordering it from outside."""
    field = values[index]
    total = np.zeros(n_leaves)
    count = np.zeros(n_leaves)
    for axis in (0, 1):
        for step in (1, -1):
            own = index
            other = np.roll(index, step, axis=axis)
            other_value = np.roll(field, step, axis=axis)
            valid = own != other
            if axis == 0:
                edge = slice(0, 1) if step == 1 else slice(-1, None)
                valid[edge, :] = False
            else:
                edge = slice(0, 1) if step == 1 else slice(-1, None)
                valid[:, edge] = False
            total += np.bincount(own[valid], weights=other_value[valid], minlength=n_leaves)
            count += np.bincount(own[valid], minlength=n_leaves)
    return np.where(count > 0, total / np.maximum(count, 1), 0.0)


def _label_boundary(
    label: npt.NDArray[np.bool_], index: npt.NDArray[np.int64], n_leaves: int
) -> npt.NDArray[np.bool_]:
    """Leaves with a finest cell whose 4-neighbour lies in a leaf of the other label."""
    fine = label[index]
    edge = np.zeros(fine.shape, dtype=bool)
    edge[1:, :] |= fine[1:, :] != fine[:-1, :]
    edge[:-1, :] |= fine[:-1, :] != fine[1:, :]
    edge[:, 1:] |= fine[:, 1:] != fine[:, :-1]
    edge[:, :-1] |= fine[:, :-1] != fine[:, 1:]
    return np.bincount(index.ravel(), weights=edge.ravel(), minlength=n_leaves) > 0


def _dilate(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    out = mask.copy()
    out[1:, :] |= mask[:-1, :]
    out[:-1, :] |= mask[1:, :]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out
