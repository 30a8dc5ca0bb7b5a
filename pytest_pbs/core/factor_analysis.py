"""Statistics across the level combinations of one pbs test with factors (pure, no I/O).

Every level combination of a test is evaluated like a test of its own (its map, scan and
verdict). :func:`analyze_factors` then looks across them: per factor, a blind-spot map per
level (the same :func:`~pytest_pbs.core.analysis.analyze`, on the rollouts of that level pooled
over the other factors), the tests of :mod:`pytest_pbs.core.stats.factors` (strata: grid cells
crossed with the other factors' levels) and which factors the blind spots depend on: a
factor's p-value is ``min(1, 2 min(p_any, p_main))`` (Bonferroni over its two permutation
tests: ``any`` sees an effect of either sign that differs between cells, ``main`` a consistent
shift with far fewer degrees of freedom), Holm-adjusted across the test's factors. Two
continuous factors with as many levels each also get a map
over their levels in place of x and y -- the same scan, on a ``L x L`` grid of levels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TypedDict

import numpy as np

from pytest_pbs.core.analysis import Analysis, analyze
from pytest_pbs.core.factors import FACTOR_TAG, FactorSpec, Level, Levels
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.stats.factors import FactorTest, factor_test
from pytest_pbs.core.stats.multiple_testing import holm
from pytest_pbs.core.stats.selection import SelectionRule
from pytest_pbs.core.workspace import Grid, Workspace

__all__ = [
    "FactorAnalysis",
    "FactorEffect",
    "FactorMap",
    "LevelRun",
    "LevelSummary",
    "analyze_factors",
]


@dataclass(frozen=True)
class LevelRun:
    """One level combination's rollouts (the input of :func:`analyze_factors`).

    Attributes
    ----------
    levels : dict
        ``{factor: level}``.
    records : tuple of RolloutRecord
        Its rollouts (error outcomes are left out of every statistic).
    key : str
        Its test key (names its report files).
    """

    levels: Levels
    records: tuple[RolloutRecord, ...]
    key: str = ""


@dataclass(frozen=True)
class LevelSummary:
    """One level of one factor, pooled over the other factors' levels.

    Attributes
    ----------
    level : object
        The level.
    analysis : Analysis
        The blind-spot analysis of its rollouts (map, scan, regions).
    """

    level: Level
    analysis: Analysis


@dataclass(frozen=True)
class FactorEffect:
    """What one factor does.

    Attributes
    ----------
    spec : FactorSpec
        The factor.
    test : FactorTest
        Its likelihood-ratio tests.
    p : float
        The factor's p-value, ``min(1, 2 min(any_p, main_p))``.
    holm_p : float
        ``p`` Holm-adjusted across the test's factors.
    levels : tuple of LevelSummary
        One map per level, in the spec's order.
    """

    spec: FactorSpec
    test: FactorTest
    p: float
    holm_p: float
    levels: tuple[LevelSummary, ...]


@dataclass(frozen=True)
class FactorMap:
    """A map over two continuous factors' levels in place of x and y.

    Attributes
    ----------
    x, y : FactorSpec
        The factors on the map's columns and rows.
    analysis : Analysis
        The analysis on the ``L x L`` grid of levels (cell ``(row, col)`` = levels
        ``(y.levels[row], x.levels[col])``), every grid cell pooled.
    """

    x: FactorSpec
    y: FactorSpec
    analysis: Analysis


@dataclass(frozen=True)
class FactorAnalysis:
    """The factor statistics of one pbs test.

    Attributes
    ----------
    effects : tuple of FactorEffect
        One per factor, in the marker's order.
    depends_on : tuple of str
        Factors whose Holm-adjusted p-value is at most ``alpha``.
    interacts : tuple of str
        Those of ``depends_on`` whose interaction p-value is at most ``alpha`` too (their
        effect differs from cell to cell: the blind spot moves or appears with the level).
    maps : tuple of FactorMap
        Maps over pairs of continuous factors.
    alpha : float
        The level.
    """

    effects: tuple[FactorEffect, ...]
    depends_on: tuple[str, ...]
    interacts: tuple[str, ...]
    maps: tuple[FactorMap, ...]
    alpha: float


def _counts(runs: Sequence[LevelRun], grid: Grid) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per run: rollouts and failures per flat cell index."""
    n_cells = grid.n * grid.n
    out = {}
    for index, run in enumerate(runs):
        valid = [r for r in run.records if not r.is_error]
        cells = np.array(
            [row * grid.n + col for row, col in (grid.cell_of(r.x, r.y) for r in valid)],
            dtype=int,
        )
        failed = np.array([r.failed for r in valid], dtype=bool)
        n = np.bincount(cells, minlength=n_cells) if len(cells) else np.zeros(n_cells, int)
        f = (
            np.bincount(cells[failed], minlength=n_cells)
            if failed.any()
            else np.zeros(n_cells, int)
        )
        out[index] = (n, f)
    return out


def _table(
    runs: Sequence[LevelRun],
    counts: Mapping[int, tuple[np.ndarray, np.ndarray]],
    specs: Sequence[FactorSpec],
    factor: FactorSpec,
) -> tuple[np.ndarray, np.ndarray]:
    """``S x L`` table: strata = (other factors' levels, cell), columns = ``factor``'s levels."""
    others = [s for s in specs if s.name != factor.name]
    strata: dict[tuple[Level, ...], int] = {}
    for run in runs:
        strata.setdefault(tuple(run.levels[s.name] for s in others), len(strata))
    n_cells = next(iter(counts.values()))[0].size
    levels = len(factor.levels)
    n = np.zeros((len(strata) * n_cells, levels), dtype=np.int64)
    f = np.zeros_like(n)
    for index, run in enumerate(runs):
        block = strata[tuple(run.levels[s.name] for s in others)] * n_cells
        column = factor.index(run.levels[factor.name])
        n[block : block + n_cells, column] += counts[index][0]
        f[block : block + n_cells, column] += counts[index][1]
    return n, f


class _AnalysisOptions(TypedDict):
    """The keyword arguments of :func:`~pytest_pbs.core.analysis.analyze` every map shares."""

    select: SelectionRule | str
    max_window: int
    alpha: float
    permutations: int
    seed: int


def _factor_map(
    runs: Sequence[LevelRun], x: FactorSpec, y: FactorSpec, scan: _AnalysisOptions
) -> FactorMap:
    """The analysis over ``x`` x ``y`` levels: each rollout placed at its levels' cell centre."""

    def edges(spec: FactorSpec) -> tuple[float, float]:
        first, last = float(spec.levels[0]), float(spec.levels[-1])  # continuous: floats
        step = (last - first) / (len(spec.levels) - 1)
        return first - step / 2, last + step / 2

    (x0, x1), (y0, y1) = edges(x), edges(y)
    grid = Grid(Workspace(x0, x1, y0, y1), len(x.levels))
    records = [
        RolloutRecord(
            x=float(run.levels[x.name]), y=float(run.levels[y.name]), failed=r.failed, seed=r.seed
        )
        for run in runs
        for r in run.records
        if not r.is_error
    ]
    return FactorMap(x, y, analyze(records, grid, **scan))


def analyze_factors(
    runs: Sequence[LevelRun],
    specs: Sequence[FactorSpec],
    grid: Grid,
    *,
    alpha: float = 0.05,
    permutations: int = 999,
    seed: int = 0,
    select: SelectionRule | str = "significant",
    max_window: int = 3,
    analyses: Mapping[str, Analysis] | None = None,
) -> FactorAnalysis:
    """Factor effects, per-level maps and factor maps of one test's level combinations.

    Parameters
    ----------
    runs
        Every level combination that reported (a missing one leaves its cells out).
    specs
        The test's factors.
    grid
        The test's search grid.
    alpha, permutations, seed, select, max_window
        As for :func:`~pytest_pbs.core.analysis.analyze`; ``permutations`` also sets the
        replicates of the factor tests, seeded from ``seed`` and the factor's index.
    analyses
        Already computed analyses by run key (a single factor's per-level map is its level
        combination's own analysis, not computed twice).

    Returns
    -------
    FactorAnalysis
    """
    scan: _AnalysisOptions = {
        "select": select,
        "max_window": max_window,
        "alpha": alpha,
        "permutations": permutations,
        "seed": seed,
    }
    counts = _counts(runs, grid)
    tests: list[FactorTest] = []
    summaries: list[tuple[LevelSummary, ...]] = []
    for index, spec in enumerate(specs):
        n, f = _table(runs, counts, specs, spec)
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), FACTOR_TAG, index]))
        tests.append(factor_test(n, f, replicates=permutations, rng=rng))
        per_level = []
        for level in spec.levels:
            members = [r for r in runs if spec.index(r.levels[spec.name]) == spec.index(level)]
            if len(specs) == 1 and len(members) == 1 and analyses and members[0].key in analyses:
                analysis = analyses[members[0].key]
            else:
                pooled = [rec for r in members for rec in r.records]
                analysis = analyze(pooled, grid, **scan)
            per_level.append(LevelSummary(level, analysis))
        summaries.append(tuple(per_level))
    own = [min(1.0, 2.0 * min(t.any_p, t.main_p)) for t in tests]
    adjusted = holm(own)
    effects = tuple(
        FactorEffect(spec, test, p, q, levels)
        for spec, test, p, q, levels in zip(specs, tests, own, adjusted, summaries, strict=True)
    )
    depends = tuple(e.spec.name for e in effects if e.holm_p <= alpha)
    interacts = tuple(
        e.spec.name for e in effects if e.holm_p <= alpha and e.test.interaction_p <= alpha
    )
    continuous = [s for s in specs if s.kind == "continuous"]
    maps = tuple(
        _factor_map(runs, a, b, scan)
        for i, a in enumerate(continuous)
        for b in continuous[i + 1 :]
        if len(a.levels) == len(b.levels)
    )
    return FactorAnalysis(effects, depends, interacts, maps, alpha)
