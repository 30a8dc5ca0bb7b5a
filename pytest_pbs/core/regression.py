"""Comparing PBS runs: new blind spots against a baseline, rises inside known ones, per cell.

Works on report dicts (docs/method.md §6 schema) so that a baseline from any earlier run, any
seed, any machine, can be compared with the current one, as long as grid and workspace match.

Two runs with the same run seed place the distractor at the same positions with the same
rollout seeds, so their outcomes are *paired* (the reports carry each rollout's seed and
outcome per cell); then every test is on the discordant pairs (exact McNemar / sign test, an
exact conditional test for the inside-vs-outside contrast). Otherwise the runs are independent
samples (Fisher exact per cell, mid-p Fisher for the global rise, a Wald test of the
contrast). Every result names its test.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pytest_pbs.core.stats.selection import ScanResult, scan_counts
from pytest_pbs.errors import PbsInputError

#: Workspaces whose bounds differ by less than this (metres) are the same workspace.
_WORKSPACE_TOLERANCE = 1e-9
#: Second entropy word of the gate's own scan (new blind spots outside the known cells).
GATE_STREAM = 0x6A7E
#: Share of each run's rollouts that must find a partner (same cell, same seed) to pair.
PAIRING_SHARE = 0.9
#: Names of the tests, as printed.
PAIRED_CELL_TEST = "exact McNemar (sign test on discordant pairs)"
INDEPENDENT_CELL_TEST = "one-sided Fisher exact (independent samples)"
GLOBAL_INDEPENDENT_TEST = "mid-p Fisher (independent samples)"
PAIRED_CONTRAST_TEST = "exact conditional test of the paired change, inside vs outside"
INDEPENDENT_CONTRAST_TEST = "Wald z of the rise inside minus the rise outside (Agresti-Caffo)"
CORRECTIONS = ("holm", "bh")

Cell = tuple[int, int]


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
            grid = int(report["grid"])
            workspace = tuple(float(v) for v in report["workspace"])
            if len(workspace) != 4:
                raise ValueError("workspace needs 4 numbers")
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
            regions = tuple(
                frozenset((int(rc[0]), int(rc[1])) for rc in region["cells"])
                for region in report["regions"]
            )
            bounds = tuple(
                tuple(float(v) for v in region["bounds"]) for region in report["regions"]
            )
            scan = report.get("scan") or {}
            windows = tuple(
                frozenset(
                    (int(w["row"]) + dr, int(w["col"]) + dc)
                    for dr in range(int(w["height"]))
                    for dc in range(int(w["width"]))
                )
                for w in scan.get("windows") or []
            )
            fr = report.get("fr")
            scan_p = report.get("scan_p")
            seed = report.get("seed")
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
                run_seed=None if seed is None else int(seed),
                windows=windows,
                permutations=int(scan["permutations"]) if scan.get("permutations") else None,
                max_window=int(scan["max_window"]) if scan.get("max_window") else None,
                outcomes=outcomes or None,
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


# --- multiple testing -----------------------------------------------------------------------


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


def benjamini_hochberg(p_values: Sequence[float]) -> list[float]:
    """Benjamini-Hochberg step-up adjusted p-values (false discovery rate control)."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i], reverse=True)
    adjusted = [1.0] * m
    running = 1.0
    for position, index in enumerate(order):
        rank = m - position
        running = min(running, m * p_values[index] / rank)
        adjusted[index] = min(1.0, running)
    return adjusted


def adjust(p_values: Sequence[float], correction: str) -> list[float]:
    """``holm`` or ``bh`` (Benjamini-Hochberg) adjusted p-values."""
    if correction == "holm":
        return holm(p_values)
    if correction == "bh":
        return benjamini_hochberg(p_values)
    raise PbsInputError(f"invalid correction {correction!r}: use holm or bh")


def tarone_family(min_p: Sequence[float], alpha: float) -> list[bool]:
    """Tarone's restriction: the hypotheses whose smallest attainable p-value is
    ``<= alpha / k`` for the smallest ``k`` with at most ``k`` such hypotheses.

    The smallest attainable p-value depends only on what the tests condition on (the
    discordant pairs, the margins), so restricting the family by it keeps the family-wise
    error of the correction applied to the family.
    """
    total = len(min_p)
    for k in range(1, total + 1):
        family = [value <= alpha / k for value in min_p]
        if sum(family) <= k:
            return family
    return [False] * total


def holm_levels(p_values: Sequence[float], alpha: float) -> list[float | None]:
    """The level at which Holm rejects each hypothesis, ``None`` for those not rejected."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i])
    levels: list[float | None] = [None] * m
    for rank, index in enumerate(order):
        level = alpha / (m - rank)
        if p_values[index] > level:
            break
        levels[index] = level
    return levels


# --- tests ----------------------------------------------------------------------------------


def rise_p_value(
    fail_before: int, n_before: int, fail_after: int, n_after: int, *, mid_p: bool = True
) -> float:
    """One-sided p-value that the failure rate rose from before to after (independent runs).

    Fisher's exact test conditional on the margins; with ``mid_p`` (default) the probability
    of the observed table counts half (the mid-p value, less conservative). 1 when a run has
    no rollouts.
    """
    if n_before == 0 or n_after == 0:
        return 1.0
    from scipy.stats import fisher_exact, hypergeom  # scipy.stats: 0.7 s, only when gating

    if not mid_p:
        table = [[fail_after, n_after - fail_after], [fail_before, n_before - fail_before]]
        return float(fisher_exact(table, alternative="greater").pvalue)
    total, failed = n_before + n_after, fail_before + fail_after
    tail = hypergeom.sf(fail_after, total, failed, n_after)
    return float(min(1.0, tail + 0.5 * hypergeom.pmf(fail_after, total, failed, n_after)))


def rise_min_p(fail_before: int, n_before: int, fail_after: int, n_after: int) -> float:
    """Smallest one-sided Fisher p-value the margins allow (all failures as late as possible)."""
    if n_before == 0 or n_after == 0:
        return 1.0
    from scipy.stats import hypergeom

    total, failed = n_before + n_after, fail_before + fail_after
    most = min(failed, n_after)
    if most == max(0, failed - n_before):
        return 1.0  # the margins fix the table
    return float(hypergeom.pmf(most, total, failed, n_after))


def sign_test_p(worse: int, better: int) -> float:
    """Exact one-sided McNemar test: ``P(X >= worse)``, ``X ~ Bin(worse + better, 1/2)``."""
    from scipy.stats import binom

    pairs = worse + better
    if pairs == 0:
        return 1.0
    return float(binom.sf(worse - 1, pairs, 0.5))


def _log_choose(n: np.ndarray | int, k: np.ndarray | int) -> np.ndarray:
    n_a, k_a = np.asarray(n, dtype=np.float64), np.asarray(k, dtype=np.float64)
    from scipy.special import gammaln  # scipy on use, not at plugin load

    return np.asarray(gammaln(n_a + 1) - gammaln(k_a + 1) - gammaln(n_a - k_a + 1))


def paired_contrast_p(
    worse_in: int, better_in: int, pairs_in: int, worse_out: int, better_out: int, pairs_out: int
) -> float:
    """Exact conditional p-value that the paired change is larger inside than outside.

    Each pair's change is +1 (worse), -1 (better) or 0. Under the null the inside pairs are a
    random subset of all pairs, so ``T = worse_in - better_in`` has a (two-colour-plus-rest)
    multivariate hypergeometric law; the p-value is ``P(T >= t_observed)``.
    """
    up, down = worse_in + worse_out, better_in + better_out
    total = pairs_in + pairs_out
    same = total - up - down
    if pairs_in == 0 or pairs_out == 0 or up + down == 0:
        return 1.0
    a = np.arange(0, min(up, pairs_in) + 1)[:, None]
    b = np.arange(0, min(down, pairs_in) + 1)[None, :]
    rest = pairs_in - a - b
    ok = (rest >= 0) & (rest <= same)
    log_p = (
        _log_choose(up, a)
        + _log_choose(down, b)
        + _log_choose(same, np.clip(rest, 0, same))
        - _log_choose(total, pairs_in)
    )
    prob = np.where(ok, np.exp(log_p), 0.0)
    observed = worse_in - better_in
    return float(min(1.0, prob[(a - b) >= observed].sum()))


def independent_contrast_p(
    fail_in_before: int,
    n_in_before: int,
    fail_out_before: int,
    n_out_before: int,
    fail_in_after: int,
    n_in_after: int,
    fail_out_after: int,
    n_out_after: int,
) -> float:
    """One-sided Wald p-value that the rise inside exceeds the rise outside.

    ``z = ((q_in' - q_out') - (q_in - q_out)) / SE`` with each rate ``q = (c + 1) / (n + 2)``
    (Agresti-Caffo's one added failure and success per group) and ``SE^2 = sum q (1 - q) /
    (n + 2)`` over the four groups.
    """
    groups = (
        (fail_in_after, n_in_after),
        (fail_out_after, n_out_after),
        (fail_in_before, n_in_before),
        (fail_out_before, n_out_before),
    )
    if any(n == 0 for _, n in groups):
        return 1.0
    q = [(c + 1) / (n + 2) for c, n in groups]
    variance = sum(r * (1 - r) / (n + 2) for r, (_, n) in zip(q, groups, strict=True))
    z = ((q[0] - q[1]) - (q[2] - q[3])) / math.sqrt(variance)
    from scipy.stats import norm

    return float(norm.sf(z))


# --- pairing --------------------------------------------------------------------------------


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


# --- per-cell comparison --------------------------------------------------------------------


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
        One-sided p-value of a rise (``test``).
    p_adjusted : float
        Adjusted over the testable cells (``correction``); 1 for a cell outside the family.
    regression : bool
        ``p_adjusted <= alpha``.
    test : str
        The test used (paired sign test or one-sided Fisher exact).
    testable : bool
        Whether the cell belongs to the family (its smallest attainable p-value is small
        enough, Tarone's rule).
    worse, better : int or None
        Discordant pairs (paired runs only).
    correction : str
        ``holm`` or ``bh``.
    """

    row: int
    col: int
    n_before: int
    failures_before: int
    n_after: int
    failures_after: int
    p_value: float
    p_adjusted: float
    regression: bool
    test: str = INDEPENDENT_CELL_TEST
    testable: bool = True
    worse: int | None = None
    better: int | None = None
    correction: str = "holm"

    @property
    def fr_before(self) -> float | None:
        """Failure rate before."""
        return self.failures_before / self.n_before if self.n_before else None

    @property
    def fr_after(self) -> float | None:
        """Failure rate after."""
        return self.failures_after / self.n_after if self.n_after else None


def compare_cells(
    before: RunSummary, after: RunSummary, alpha: float = 0.05, correction: str = "holm"
) -> list[CellChange]:
    """Per-cell one-sided test of a rise, adjusted over the testable cells, row-major.

    Paired runs (:func:`pair_runs`): exact McNemar on each cell's discordant pairs; otherwise
    the one-sided Fisher exact test (its mid-p value is not used here: at Holm's small levels
    its size exceeds the level). The family is restricted to the cells that can reach significance
    (:func:`tarone_family`), then adjusted by Holm (family-wise error) or
    Benjamini-Hochberg (``correction="bh"``, false discovery rate).
    """
    check_compatible(after, before)
    if correction not in CORRECTIONS:
        raise PbsInputError(f"invalid correction {correction!r}: use holm or bh")
    pairing = pair_runs(before, after)
    cells = [(r, c) for r in range(before.grid) for c in range(before.grid)]
    raw: list[float] = []
    least: list[float] = []
    for cell in cells:
        if pairing is not None:
            worse, better = int(pairing.worse[cell]), int(pairing.better[cell])
            raw.append(sign_test_p(worse, better))
            least.append(0.5 ** (worse + better) if worse + better else 1.0)
        else:
            args = (
                int(before.failures[cell]),
                int(before.n[cell]),
                int(after.failures[cell]),
                int(after.n[cell]),
            )
            # The exact test, not mid-p: under Holm's small per-cell levels the mid-p value's
            # size exceeds its level (measured: family-wise false alarms 0.095 at alpha 0.05).
            raw.append(rise_p_value(*args, mid_p=False))
            least.append(rise_min_p(*args))
    family = tarone_family(least, alpha)
    tested = [p for p, inside in zip(raw, family, strict=True) if inside]
    adjusted_tested = iter(adjust(tested, correction) if tested else [])
    adjusted = [next(adjusted_tested) if inside else 1.0 for inside in family]
    return [
        CellChange(
            row=r,
            col=c,
            n_before=int(before.n[r, c]),
            failures_before=int(before.failures[r, c]),
            n_after=int(after.n[r, c]),
            failures_after=int(after.failures[r, c]),
            p_value=p,
            p_adjusted=q,
            regression=inside and q <= alpha,
            test=PAIRED_CELL_TEST if pairing is not None else INDEPENDENT_CELL_TEST,
            testable=inside,
            worse=None if pairing is None else int(pairing.worse[r, c]),
            better=None if pairing is None else int(pairing.better[r, c]),
            correction=correction,
        )
        for (r, c), p, q, inside in zip(cells, raw, adjusted, family, strict=True)
    ]


# --- the baseline gate ----------------------------------------------------------------------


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
        ``"new"`` (outside every known cell, with a significant window of the gate's own
        scan in it), ``"known"`` (a baseline region the current run still selects),
        ``"gone"`` (a baseline region this run no longer selects), ``"rise"`` (a baseline
        region whose failure rate rose more than outside it, significantly).
    p_value : float or None
        Known regions: the contrast test's p-value (inside vs outside); new regions: the
        gate scan's p-value of the window found there.
    """

    cells: tuple[Cell, ...]
    bounds: tuple[float, float, float, float]
    status: str
    p_value: float | None = None


@dataclass(frozen=True)
class GlobalChange:
    """The failure rate outside the known blind spots, before and after.

    Attributes
    ----------
    fr_before, fr_after : float or None
        Failure rates outside the known cells.
    p_value, p_adjusted : float
        One-sided p-value of a rise (``test``) and its Holm-adjusted value in the gate.
    test : str
        Paired sign test or mid-p Fisher.
    """

    fr_before: float | None
    fr_after: float | None
    p_value: float
    p_adjusted: float
    test: str


@dataclass(frozen=True)
class BaselineGate:
    """Outcome of gating a run against a baseline.

    Attributes
    ----------
    regions : tuple of RegionStatus
        New, known, risen and gone regions.
    reasons : tuple of str
        Why the gate failed (empty when it passed).
    paired : bool
        Whether the runs were paired (same run seed, matched rollouts).
    new_p : float
        p-value of the gate's scan for a blind spot outside the known cells.
    global_change : GlobalChange or None
        The failure rate outside the known cells.
    tests : tuple of str
        The tests used, as printed.
    """

    regions: tuple[RegionStatus, ...]
    reasons: tuple[str, ...]
    paired: bool = False
    new_p: float = 1.0
    global_change: GlobalChange | None = None
    tests: tuple[str, ...] = ()

    @property
    def passed(self) -> bool:
        """True when no new blind spot, region rise or global rise was found."""
        return not self.reasons


def _cells_text(cells: Sequence[Cell]) -> str:
    return " ".join(f"r{r}c{c}" for r, c in sorted(cells))


def _mask(cells: frozenset[Cell] | set[Cell], grid: int) -> np.ndarray:
    mask = np.zeros((grid, grid), dtype=bool)
    for r, c in cells:
        mask[r, c] = True
    return mask


def _bounds(current: RunSummary, cells: Sequence[Cell]) -> tuple[float, float, float, float]:
    x0, x1, y0, y1 = current.workspace
    dx, dy = (x1 - x0) / current.grid, (y1 - y0) / current.grid
    return (
        x0 + min(c for _, c in cells) * dx,
        x0 + (max(c for _, c in cells) + 1) * dx,
        y0 + min(r for r, _ in cells) * dy,
        y0 + (max(r for r, _ in cells) + 1) * dy,
    )


def known_cells(baseline: RunSummary) -> set[Cell]:
    """The baseline's blind-spot cells that carry evidence: its scan's accepted windows and
    the regions overlapping one (every region when the baseline ran no scan). Noise cells that
    ``top:M`` or ``kneedle`` add to a baseline are not known blind spots, so they cannot hide
    a new one."""
    windows: set[Cell] = set().union(*baseline.windows) if baseline.windows else set()
    if baseline.permutations is None:
        return set().union(*baseline.regions) if baseline.regions else set()
    known = set(windows)
    for cells in baseline.regions:
        if cells & windows:
            known |= cells
    return known


def gate_scan(current: RunSummary, removed: np.ndarray, alpha: float) -> ScanResult:
    """The gate's window scan of the current run with the ``removed`` cells left out.

    Uses the current run's ``R`` and ``W`` (999 and 3 when its report has no scan) and a
    stream seeded by its run seed, so the gate is deterministic.
    """
    seed = current.run_seed if current.run_seed is not None else 0
    return scan_counts(
        current.n,
        current.failures,
        max_window=current.max_window or 3,
        permutations=current.permutations or 999,
        alpha=alpha,
        rng=np.random.default_rng(np.random.SeedSequence([seed, GATE_STREAM])),
        removed=removed,
    )


def gate_against_baseline(
    current: RunSummary, baseline: RunSummary, alpha: float = 0.05
) -> BaselineGate:
    """Fail on a new blind spot, a rise inside a known one, or a rise everywhere else.

    *Known cells* are the baseline's evidence-backed blind-spot cells (:func:`known_cells`),
    plus the cells of any current window or region that overlaps them. The family
    of the gate, Holm-adjusted at ``alpha``:

    - **new blind spot**: the window scan of the current run with the known cells (and their
      rollouts) left out (:func:`gate_scan`); a current region outside the known cells is
      *new* only when a window accepted by this scan lies in it (a window with no selected
      region around it is reported by its own cells). So ``top:M``, ``kneedle`` and
      ``mixture`` noise cells are never new blind spots by themselves.
    - **rise inside each baseline region, on the contrast**: the change inside against the
      change outside the known cells (paired: :func:`paired_contrast_p`; independent:
      :func:`independent_contrast_p`), so a policy worse everywhere is not a region rise;
    - **global rise**: the failure rate outside the known cells (paired: sign test on the
      discordant pairs; independent: mid-p Fisher, one test).
    """
    check_compatible(current, baseline)
    grid = current.grid
    known = known_cells(baseline)
    for cells in (*current.windows, *current.regions):
        if cells & known:
            known |= cells
    known_mask = _mask(known, grid)
    pairing = pair_runs(baseline, current)
    scan = gate_scan(current, known_mask, alpha)

    outside = ~known_mask
    raw: list[float] = [scan.p_value]
    region_masks = [_mask(cells, grid) for cells in baseline.regions]
    for inside in region_masks:
        if pairing is not None:
            raw.append(
                paired_contrast_p(
                    int(pairing.worse[inside].sum()),
                    int(pairing.better[inside].sum()),
                    int(pairing.pairs[inside].sum()),
                    int(pairing.worse[outside].sum()),
                    int(pairing.better[outside].sum()),
                    int(pairing.pairs[outside].sum()),
                )
            )
        else:
            raw.append(
                independent_contrast_p(
                    int(baseline.failures[inside].sum()),
                    int(baseline.n[inside].sum()),
                    int(baseline.failures[outside].sum()),
                    int(baseline.n[outside].sum()),
                    int(current.failures[inside].sum()),
                    int(current.n[inside].sum()),
                    int(current.failures[outside].sum()),
                    int(current.n[outside].sum()),
                )
            )
    if pairing is not None:
        global_p = sign_test_p(
            int(pairing.worse[outside].sum()), int(pairing.better[outside].sum())
        )
    else:
        global_p = rise_p_value(
            int(baseline.failures[outside].sum()),
            int(baseline.n[outside].sum()),
            int(current.failures[outside].sum()),
            int(current.n[outside].sum()),
        )
    raw.append(global_p)
    adjusted = holm(raw)
    levels = holm_levels(raw, alpha)

    statuses: list[RegionStatus] = []
    reasons: list[str] = []
    new_level = levels[0]
    if new_level is not None:
        reported: set[frozenset[Cell]] = set()
        for window in scan.accepted:
            if window.p_value > new_level:
                break
            cells = frozenset(window.cells())
            around = [region for region in current.regions if region & cells and not region & known]
            found = around[0] if around else cells
            if found in reported:
                continue
            reported.add(found)
            ordered = tuple(sorted(found))
            bounds = _bounds(current, ordered)
            statuses.append(RegionStatus(ordered, bounds, "new", window.p_value))
            x0, x1, y0, y1 = bounds
            reasons.append(
                f"new blind spot: cells {_cells_text(ordered)}, x [{x0:.3f}, {x1:.3f}] "
                f"y [{y0:.3f}, {y1:.3f}] (outside every known blind spot; gate scan p = "
                f"{window.p_value:.3g}, Holm p = {adjusted[0]:.3g} <= {alpha:g})"
            )
    contrast = PAIRED_CONTRAST_TEST if pairing is not None else INDEPENDENT_CONTRAST_TEST
    current_cells: set[Cell] = set().union(*current.regions) if current.regions else set()
    for index, (cells, bounds) in enumerate(
        zip(baseline.regions, baseline.region_bounds, strict=True), start=1
    ):
        p = adjusted[index]
        if p <= alpha:
            status = "rise"
            reasons.append(
                "failure rose inside the known blind spot "
                f"{_cells_text(list(cells))} more than outside it ({contrast}, Holm p = "
                f"{p:.3g} <= {alpha:g})"
            )
        elif cells & current_cells:
            status = "known"
        else:
            status = "gone"
        statuses.append(RegionStatus(tuple(sorted(cells)), bounds, status, raw[index]))
    fr_before = _rate(baseline.failures[outside].sum(), baseline.n[outside].sum())
    fr_after = _rate(current.failures[outside].sum(), current.n[outside].sum())
    global_test = PAIRED_CELL_TEST if pairing is not None else GLOBAL_INDEPENDENT_TEST
    change = GlobalChange(fr_before, fr_after, global_p, adjusted[-1], global_test)
    if adjusted[-1] <= alpha:
        reasons.append(
            "failure rate rose outside the known blind spots (a global FR rise, not a blind "
            f"spot): {_fmt(fr_before)} -> {_fmt(fr_after)} ({global_test}, Holm p = "
            f"{adjusted[-1]:.3g} <= {alpha:g})"
        )
    return BaselineGate(
        regions=tuple(statuses),
        reasons=tuple(reasons),
        paired=pairing is not None,
        new_p=scan.p_value,
        global_change=change,
        tests=(
            "window scan without the known cells",
            contrast,
            global_test,
        ),
    )


def _rate(failures: int, n: int) -> float | None:
    return float(failures) / float(n) if n else None


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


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
