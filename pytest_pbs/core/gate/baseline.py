"""The baseline gate (``--pbs-baseline``, ``--pbs-compare``): did this run get worse than an
earlier run of the same test, and where?

Every test is two-sample, the current run against the baseline, and valid under *the same
policy* whatever the cells' failure rates, the rollouts per cell or the cells missing from
either run (docs/statistics.md §5). One Holm family at ``alpha``:

- **rise somewhere**: the two-sample window scan
  (:func:`~pytest_pbs.core.stats.rise_scan.rise_scan`) of every cell;
- **rise inside each known blind spot** (:func:`known_cells`), more than outside the known
  cells: Fisher's exact test on the discordant pairs (paired runs) or the contrast with run
  labels permuted per cell;
- **global rise** over every cell both runs have: the sign test on the discordant pairs, or
  the exact stratified test (each cell its own stratum).

After a rejection a second pass names what changed (:func:`~pytest_pbs.core.gate.changes.
find_changes`): windows outside the known cells are a *new* blind spot, or a known one that
*grew* (*moved*, when the scan for a fall finds it fell); the rise and global tests are
computed again without the changed cells, so the reasons never contradict each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pytest_pbs.core.gate.changes import (
    Findings,
    bounds_of,
    cells_text,
    find_changes,
    known_regions,
    known_status,
)
from pytest_pbs.core.gate.runs import Cell, Pairing, RunSummary, check_compatible, pair_runs
from pytest_pbs.core.stats.multiple_testing import holm, holm_levels
from pytest_pbs.core.stats.rise_scan import (
    CellScores,
    RiseScan,
    independent_scores,
    paired_scores,
    permutations_for,
    rise_scan,
    set_contrast_p,
)
from pytest_pbs.core.stats.two_sample import (
    DISCORDANT_CONTRAST_TEST,
    PAIRED_CELL_TEST,
    PERMUTED_CONTRAST_TEST,
    SCAN_TEST_INDEPENDENT,
    SCAN_TEST_PAIRED,
    STRATIFIED_TEST,
    discordant_contrast_p,
    sign_test_p,
    stratified_rise_p,
)
from pytest_pbs.errors import PbsInputError

#: Second entropy word of the gate's null draws.
GATE_STREAM = 0x6A7E

__all__ = [
    "GATE_STREAM",
    "BaselineGate",
    "GlobalChange",
    "RegionStatus",
    "gate_against_baseline",
    "known_cells",
    "known_regions",
]


@dataclass(frozen=True)
class RegionStatus:
    """A blind spot of either run and how it changed.

    Attributes
    ----------
    cells : tuple of (row, col)
        The cells: a known blind spot's (the baseline's), or those where failure rose.
    bounds : tuple of float
        World bounds ``(xmin, xmax, ymin, ymax)``.
    status : str
        Known blind spots: ``"known"`` (no significant change), ``"rise"`` (failure rose
        inside it more than outside), ``"moved"`` (it fell while cells next to it rose),
        ``"shrank"`` (it fell, this run still selects part of it), ``"gone"`` (it fell, this
        run selects none of it). Changes: ``"grew"`` (cells next to a known blind spot rose),
        ``"moved to"`` (the same, where the known spot fell), ``"new"`` (cells away from every
        known blind spot rose).
    p_value : float or None
        Known blind spots: the raw p-value of the rise test; changes: the scan step's p-value.
    next_to : tuple of (row, col)
        For ``"grew"`` / ``"moved to"``: the cells of the known blind spots it touches.
    """

    cells: tuple[Cell, ...]
    bounds: tuple[float, float, float, float]
    status: str
    p_value: float | None = None
    next_to: tuple[Cell, ...] = ()


@dataclass(frozen=True)
class GlobalChange:
    """The failure rate over the cells of the global test (every cell both runs have, less
    those of a blind spot that changed), before and after.

    Attributes
    ----------
    fr_before, fr_after : float or None
        Failure rates over those cells that both runs have.
    p_value, p_adjusted : float
        One-sided p-value of a rise (``test``) and its Holm-adjusted value in the gate.
    test : str
        Sign test on the discordant pairs, or the exact stratified test.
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
        Changes (new, grew, moved to), then every known blind spot with its status.
    reasons : tuple of str
        Why the gate failed (empty when it passed), one per change, none contradicting another.
    paired : bool
        Whether the runs were paired (same run seed, matched rollouts).
    new_p : float
        p-value of the two-sample scan outside the known blind spots.
    global_change : GlobalChange or None
        The failure rate outside the blind spots.
    tests : tuple of str
        The tests used, as printed.
    notes : tuple of str
        What improved (a known blind spot that shrank or is gone): said, never a failure.
    permutations : int
        Null draws ``R`` of the Monte Carlo tests.
    """

    regions: tuple[RegionStatus, ...]
    reasons: tuple[str, ...]
    paired: bool = False
    new_p: float = 1.0
    global_change: GlobalChange | None = None
    tests: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    permutations: int = 0

    @property
    def passed(self) -> bool:
        """True when no new or grown blind spot, region rise or global rise was found."""
        return not self.reasons


def known_cells(baseline: RunSummary) -> set[Cell]:
    """The baseline's blind-spot cells that carry evidence: the cells (with rollouts) of its
    scan's accepted windows; every region's cells when the baseline ran no scan. The cells that
    ``top:M``, ``kneedle`` or ``mixture`` add to a baseline's selection are not known blind
    spots, so they neither hide a change nor enter the family."""
    if baseline.permutations is None:
        return set().union(*baseline.regions) if baseline.regions else set()
    windows: set[Cell] = set().union(*baseline.windows) if baseline.windows else set()
    return {cell for cell in windows if baseline.n[cell] > 0}


@dataclass(frozen=True)
class _Evidence:
    """What every test of one gate reads."""

    current: RunSummary
    baseline: RunSummary
    pairing: Pairing | None
    scores: CellScores
    draws: np.ndarray
    known: np.ndarray
    regions: tuple[frozenset[Cell], ...]


def _evidence(
    current: RunSummary, baseline: RunSummary, alpha: float, permutations: int | None
) -> _Evidence:
    pairing = pair_runs(baseline, current)
    if pairing is not None:
        scores = paired_scores(pairing.worse, pairing.better)
    else:
        scores = independent_scores(baseline.n, baseline.failures, current.n, current.failures)
    known = known_cells(baseline)
    regions = tuple(known_regions(known, current.grid))
    family = 2 + len(regions)
    if permutations is None:
        permutations = permutations_for(family, alpha)
    elif (permutations + 1) * alpha < family:
        raise PbsInputError(
            f"gate permutations R = {permutations}: its smallest Monte Carlo p-value "
            f"1/(R+1) is above the smallest Holm level alpha/{family} = {alpha / family:.4g}, "
            f"so the gate could never fail; use R >= {permutations_for(family, alpha)}"
        )
    seeds = [current.run_seed or 0, baseline.run_seed or 0, GATE_STREAM]
    rng = np.random.default_rng(np.random.SeedSequence(seeds))
    mask = np.zeros((current.grid, current.grid), dtype=bool)
    for cell in known:
        mask[cell] = True
    return _Evidence(
        current, baseline, pairing, scores, scores.draw(permutations, rng), mask, regions
    )


def _mask(cells: frozenset[Cell] | set[Cell], grid: int) -> np.ndarray:
    mask = np.zeros((grid, grid), dtype=bool)
    for cell in cells:
        mask[cell] = True
    return mask


def _rise_p(evidence: _Evidence, inside: np.ndarray, rest: np.ndarray) -> float:
    """One-sided p-value that failure rose more inside than in ``rest``."""
    pairing = evidence.pairing
    if pairing is not None:
        return discordant_contrast_p(
            int(pairing.worse[inside].sum()),
            int(pairing.better[inside].sum()),
            int(pairing.worse[rest].sum()),
            int(pairing.better[rest].sum()),
        )
    return set_contrast_p(evidence.scores, evidence.draws, inside, rest)[1]


def _rate_p(evidence: _Evidence, cells: np.ndarray) -> float:
    """One-sided p-value that failure rose over ``cells``."""
    pairing = evidence.pairing
    if pairing is not None:
        return sign_test_p(int(pairing.worse[cells].sum()), int(pairing.better[cells].sum()))
    before, after = evidence.baseline, evidence.current
    return stratified_rise_p(
        before.n[cells], before.failures[cells], after.n[cells], after.failures[cells]
    )


def _fall_p(evidence: _Evidence, alpha: float) -> list[float]:
    """Per known blind spot, the smallest p-value of the windows over it that the scan for a
    *fall* (of every cell, at ``alpha``) accepted; 1 where none. Exact like the rise scan, so
    under the same policy a fall is said with probability at most ``alpha``."""
    scan = rise_scan(
        evidence.scores,
        evidence.draws,
        np.zeros_like(evidence.known),
        max_window=evidence.current.max_window or 3,
        level=alpha,
        fall=True,
    )
    return [
        min((w.p_value for w in scan.accepted if region & set(w.cells())), default=1.0)
        for region in evidence.regions
    ]


def _family(
    evidence: _Evidence, scan_p: float, rest: np.ndarray, global_cells: np.ndarray
) -> list[float]:
    """``[scan, rise of each known blind spot against rest, global rise]`` raw p-values."""
    grid = evidence.current.grid
    rises = [_rise_p(evidence, _mask(region, grid), rest) for region in evidence.regions]
    return [scan_p, *rises, _rate_p(evidence, global_cells)]


def _scan(evidence: _Evidence, level: float | None, *, outside: bool = False) -> RiseScan:
    """The two-sample scan of every cell, or (``outside``) of the cells outside the known."""
    return rise_scan(
        evidence.scores,
        evidence.draws,
        evidence.known if outside else np.zeros_like(evidence.known),
        max_window=evidence.current.max_window or 3,
        level=level,
    )


def gate_against_baseline(
    current: RunSummary,
    baseline: RunSummary,
    alpha: float = 0.05,
    permutations: int | None = None,
) -> BaselineGate:
    """Fail on a new or grown blind spot, a rise inside a known one, or a rise elsewhere.

    First pass, one Holm family at ``alpha``: the two-sample scan of every cell, each known
    blind spot's rise against the cells outside the known ones, the global rise over every
    cell. None of these regions depends on the baseline's counts beyond its known cells, and
    the rise tests are conservative there, so under the same policy the gate fails with
    probability at most ``alpha``. When anything is rejected, a second pass names it: the
    scan's windows are accepted at its Holm level and read against the known blind spots
    (:func:`~pytest_pbs.core.gate.changes.find_changes`), and the rise and global tests are
    computed again without the cells that changed (so a new blind spot is not also a global
    rise). A second pass runs only after a first-pass rejection, so it adds no false alarm.

    Parameters
    ----------
    current, baseline
        The two runs (:meth:`RunSummary.from_report`).
    alpha
        Family-wise error level.
    permutations
        Null draws ``R`` of the Monte Carlo tests (default: enough for the smallest Holm
        level, :func:`~pytest_pbs.core.stats.rise_scan.permutations_for`).

    Raises
    ------
    PbsInputError
        If the runs are not comparable, or ``R`` is too small for the family.
    """
    check_compatible(current, baseline)
    evidence = _evidence(current, baseline, alpha, permutations)
    grid = current.grid
    first = _scan(evidence, None)
    rest, global_cells = ~evidence.known, np.ones((grid, grid), dtype=bool)
    raw = _family(evidence, first.p_value, rest, global_cells)
    levels = holm_levels(raw, alpha)
    scan_adjusted = holm(raw)[0]
    fall = _fall_p(evidence, alpha)
    findings = Findings([], {})
    if any(level is not None for level in levels):
        findings, rest, global_cells = _second_pass(evidence, levels, fall, alpha)
        raw = _family(evidence, first.p_value, rest, global_cells)
    adjusted = holm(raw)
    adjusted[0] = scan_adjusted
    tests = _Tests(raw, adjusted, fall, levels[0] if levels[0] is not None else alpha)
    return _assemble(evidence, tests, findings, global_cells, alpha)


def _second_pass(
    evidence: _Evidence, levels: Sequence[float | None], fall: Sequence[float], alpha: float
) -> tuple[Findings, np.ndarray, np.ndarray]:
    """``(findings, rest, global cells)`` once the first pass rejected something.

    With the scan rejected at its Holm level, the scan of every cell and the scan outside the
    known cells accept their windows at that level; the cells of either leave the rest (the
    cells the region tests compare with) and the global test, and so do the known blind spots
    that rose."""
    grid = evidence.current.grid
    level = levels[0]
    everywhere = _scan(evidence, level).accepted if level is not None else ()
    outside = _scan(evidence, level, outside=True).accepted if level is not None else ()
    changed = np.zeros((grid, grid), dtype=bool)
    for window in (*everywhere, *outside):
        for cell in window.cells():
            changed[cell] = True
    known = {(int(r), int(c)) for r, c in zip(*np.nonzero(evidence.known), strict=True)}
    findings = find_changes(
        evidence.current, (everywhere, outside), evidence.regions, known, fall, alpha
    )
    global_cells = ~changed
    for index, region in enumerate(evidence.regions):
        if index in findings.risen or levels[1 + index] is not None:
            global_cells &= ~_mask(region, grid)
    return findings, ~evidence.known & ~changed, global_cells


@dataclass(frozen=True)
class _Tests:
    raw: Sequence[float]
    adjusted: Sequence[float]
    fall: Sequence[float]
    level: float


def _assemble(
    evidence: _Evidence, tests: _Tests, findings: Findings, global_cells: np.ndarray, alpha: float
) -> BaselineGate:
    """The gate's regions, reasons and notes from its tests (changes first)."""
    paired = evidence.pairing is not None
    scan_test = SCAN_TEST_PAIRED if paired else SCAN_TEST_INDEPENDENT
    contrast = DISCORDANT_CONTRAST_TEST if paired else PERMUTED_CONTRAST_TEST
    global_test = PAIRED_CELL_TEST if paired else STRATIFIED_TEST
    changes = findings.changes
    reasons = [change.reason(scan_test, tests.level) for change in changes]
    statuses = [
        RegionStatus(c.cells, c.bounds, c.kind, c.p_value, tuple(sorted(set().union(*c.next_to))))
        for c in changes
    ]
    known, rise_reasons, notes = _known_statuses(evidence, tests, findings, contrast, alpha)
    reasons += rise_reasons
    change = _global_change(evidence, global_cells, tests.raw[-1], tests.adjusted[-1], global_test)
    if tests.adjusted[-1] <= alpha:
        where = "outside the blind spots above" if reasons else "across the map"
        reasons.append(
            f"failure rate rose {where} (a global FR rise, not a blind spot): "
            f"{_fmt(change.fr_before)} -> {_fmt(change.fr_after)} "
            f"({global_test}, Holm p = {tests.adjusted[-1]:.3g} <= {alpha:g})"
        )
    return BaselineGate(
        regions=(*statuses, *known),
        reasons=tuple(reasons),
        paired=paired,
        new_p=tests.raw[0],
        global_change=change,
        tests=(scan_test, contrast, global_test),
        notes=tuple(notes),
        permutations=int(evidence.draws.shape[0]),
    )


def _rise_reason(
    cells: tuple[Cell, ...], adjusted: float, scan_p: float | None, tests: tuple[str, str, float]
) -> str:
    contrast, scan_test, level = tests
    if scan_p is None:
        return (
            f"failure rose inside the known blind spot {cells_text(cells)} more than outside "
            f"it ({contrast}, Holm p = {adjusted:.3g})"
        )
    return (
        f"failure rose inside the known blind spot {cells_text(cells)} ({scan_test} p = "
        f"{scan_p:.3g} <= Holm level {level:.3g}; {contrast}, Holm p = {adjusted:.3g})"
    )


def _known_statuses(
    evidence: _Evidence, tests: _Tests, findings: Findings, contrast: str, alpha: float
) -> tuple[list[RegionStatus], list[str], list[str]]:
    """Each known blind spot's status, the reasons of those that rose, notes of those that fell."""
    statuses: list[RegionStatus] = []
    reasons: list[str] = []
    notes: list[str] = []
    current = evidence.current
    scan_test = SCAN_TEST_PAIRED if evidence.pairing is not None else SCAN_TEST_INDEPENDENT
    for index, region in enumerate(evidence.regions):
        adjusted, fall = tests.adjusted[1 + index], tests.fall[index]
        by_scan = findings.risen.get(index)
        risen = adjusted <= alpha or by_scan is not None
        status = known_status(region, risen, fall, findings.changes, current, alpha)
        cells = tuple(sorted(region))
        statuses.append(
            RegionStatus(cells, bounds_of(current, cells), status, tests.raw[1 + index])
        )
        if status == "rise":
            scan_p = None if adjusted <= alpha else by_scan
            reasons.append(
                _rise_reason(cells, adjusted, scan_p, (contrast, scan_test, tests.level))
            )
        elif status in ("shrank", "gone"):
            word = "shrank" if status == "shrank" else "is gone (this run selects none of it)"
            notes.append(
                f"known blind spot {cells_text(cells)} {word}: it fails less than in the "
                f"baseline (two-sample scan for a fall, p = {fall:.3g})"
            )
    return statuses, reasons, notes


def _global_change(
    evidence: _Evidence, rest: np.ndarray, p_value: float, p_adjusted: float, test: str
) -> GlobalChange:
    before, after = evidence.baseline, evidence.current
    both = rest & (before.n > 0) & (after.n > 0)
    return GlobalChange(
        _rate(before.failures[both].sum(), before.n[both].sum()),
        _rate(after.failures[both].sum(), after.n[both].sum()),
        p_value,
        p_adjusted,
        test,
    )


def _rate(failures: int, n: int) -> float | None:
    return float(failures) / float(n) if n else None


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"
