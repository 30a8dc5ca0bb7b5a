"""The retrain-aware gate: a candidate checkpoint against a *family* of baseline runs (the same
recipe trained with several seeds), passing what is within retrain variation.

A single baseline knows rollout noise only: a retrained checkpoint differs from it by more
(the edge of its blind spot moves, its failure rate shifts), so the two-sample gate calls an
honest retrain a regression. With a family of ``J >= 2`` checkpoints the gate fits how much
maps move between checkpoints (:mod:`pytest_pbs.core.stats.retrain`) and asks whether the
candidate is *one more of them*. One Holm family at ``alpha``:

- **blind spot beyond retrain variation**: the largest window ``z`` of the candidate, its
  failures in the window against what the family's map and the candidate's own level predict,
  over the window's shape dispersion (``z = (o - e) / sqrt(D v (1 + 1/J))``); its p-value
  and the windows beyond (``z`` above the null maximum's critical value, single-step max-T)
  come from simulated families and candidates (parametric bootstrap);
- **rise inside each known blind spot** (the cells at least half the family's scans found):
  the prediction ``t`` of the candidate's logit failure rate there from the family's, ``J -
  1`` degrees of freedom (exact for normal logits; a retrain's spot rate varies mostly
  with the checkpoint's own shift, which a studentised statistic of ``J`` values carries);
- **failure rate beyond the family's**: the same prediction ``t`` of the logit FR.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pytest_pbs.core.gate.changes import bounds_of, cells_text, known_regions, where_text
from pytest_pbs.core.gate.runs import Cell, RunSummary, check_compatible
from pytest_pbs.core.stats.multiple_testing import holm, holm_levels
from pytest_pbs.core.stats.regions import connected_regions
from pytest_pbs.core.stats.retrain import (
    SHAPES,
    RetrainModel,
    checkpoint_effects,
    fit_family,
    fit_model,
    simulate_family,
    window_sums,
)
from pytest_pbs.core.stats.rise_scan import monte_carlo_p, permutations_for
from pytest_pbs.errors import PbsInputError

#: Second entropy word of the family gate's simulations.
FAMILY_STREAM = 0xFA17
FAMILY_SCAN_TEST = "retrain-variation window scan (parametric bootstrap of the family)"
FAMILY_FR_TEST = "prediction t of the logit FR from the family's"


@dataclass(frozen=True)
class FamilyChange:
    """Cells whose failures are beyond retrain variation.

    Attributes
    ----------
    cells : tuple of (row, col)
        The cells (windows beyond, edge-connected ones together).
    bounds : tuple of float
        World bounds.
    kind : str
        ``"new"``, ``"grew"`` (touching a known blind spot) or ``"rise"`` (inside one).
    z : float
        The largest window ``z`` among them.
    """

    cells: tuple[Cell, ...]
    bounds: tuple[float, float, float, float]
    kind: str
    z: float


@dataclass(frozen=True)
class FamilyGate:
    """Outcome of gating a candidate against a family of checkpoints.

    Attributes
    ----------
    reasons : tuple of str
        Why the candidate is beyond retrain variation (empty when within).
    changes : tuple of FamilyChange
        Where.
    summary : str
        One line: within or beyond, and how the candidate compares with the family.
    model : RetrainModel
        The fitted retrain variation.
    dispersion : tuple of float
        The family's window dispersion per shape of :data:`~pytest_pbs.core.stats.retrain.SHAPES`.
    fr_family : tuple of float
        The family's failure rates; ``fr`` the candidate's.
    scan_p, fr_p : float
        Raw p-values of the window scan and of the failure rate.
    region_p : tuple of float
        Raw p-values of each known blind spot's rise.
    replicates : int
        Simulated families.
    """

    reasons: tuple[str, ...]
    changes: tuple[FamilyChange, ...]
    summary: str
    model: RetrainModel
    dispersion: tuple[float, ...]
    fr_family: tuple[float, ...]
    fr: float
    scan_p: float
    fr_p: float
    region_p: tuple[float, ...]
    replicates: int

    @property
    def passed(self) -> bool:
        """True when the candidate is within retrain variation."""
        return not self.reasons


def family_known_cells(family: Sequence[RunSummary]) -> set[Cell]:
    """Cells in the scan windows of at least half the family's runs (its consensus blind spot)."""
    counts: dict[Cell, int] = {}
    for run in family:
        cells = set().union(*run.windows) if run.windows else set()
        for cell in cells:
            counts[cell] = counts.get(cell, 0) + 1
    need = math.ceil(len(family) / 2)
    return {cell for cell, count in counts.items() if count >= need}


def _window_z(n: np.ndarray, c: np.ndarray, side: int, live: np.ndarray) -> np.ndarray:
    """Candidate ``z`` per window (``-inf`` where not scored); runs ``(..., J + 1, cells)``,
    candidate last."""
    fit = fit_family(n[..., :-1, :], c[..., :-1, :], side, live)
    runs = n.shape[-2] - 1
    n_c, c_c = n[..., -1, :] * live, c[..., -1, :] * live
    a_c = checkpoint_effects(n_c[..., None, :], c_c[..., None, :], fit.mu)[..., 0]
    p = 1.0 / (1.0 + np.exp(-(fit.mu + a_c[..., None])))
    windows = []
    for index, (h, w) in enumerate(SHAPES):
        if h > side or w > side:
            continue
        full = window_sums(live.astype(np.float64), side, h, w) == h * w
        e, v = window_sums(n_c * p, side, h, w), window_sums(n_c * p * (1 - p), side, h, w)
        scale = fit.dispersion[..., index, None] * v * (1 + 1 / runs)
        z = (window_sums(c_c, side, h, w) - e) / np.sqrt(np.maximum(scale, 1e-12))
        windows.append(np.where(full & (v > 1e-9), z, -np.inf))
    return np.concatenate(windows, axis=-1)


def _prediction_p(family: Sequence[float], value: float) -> float:
    """One-sided p-value of ``value`` as one more draw of ``family`` (logits): the prediction
    ``t = (value - mean) / (s sqrt(1 + 1/J))`` with ``J - 1`` degrees of freedom."""
    from scipy.stats import t as student

    logits = np.asarray(family, dtype=np.float64)
    spread = float(np.std(logits, ddof=1))
    if spread <= 0:
        return 1.0
    t = (value - float(logits.mean())) / (spread * math.sqrt(1 + 1 / logits.size))
    return float(student.sf(t, logits.size - 1))


def _logit_rate(run: RunSummary, cells: np.ndarray) -> float:
    """The logit of the run's failure rate over ``cells`` (flat mask), half a failure added."""
    rate = (run.failures.ravel()[cells].sum() + 0.5) / (run.n.ravel()[cells].sum() + 1.0)
    return float(math.log(rate / (1 - rate)))


def _rate_ps(
    family: Sequence[RunSummary], current: RunSummary, live: np.ndarray, masks: np.ndarray
) -> tuple[list[float], float]:
    """``(region p-values, FR p-value)``: each the prediction ``t`` of the candidate's logit
    rate (over a known blind spot's cells, or every cell) from the family's."""
    sets = [live & mask for mask in masks] + [live]
    ps = [
        _prediction_p([_logit_rate(run, cells) for run in family], _logit_rate(current, cells))
        for cells in sets
    ]
    return ps[:-1], ps[-1]


def _rate(run: RunSummary, live: np.ndarray) -> float:
    return float((run.failures.ravel()[live].sum() + 0.5) / (run.n.ravel()[live].sum() + 1.0))


def _window_cells(side: int) -> list[tuple[Cell, ...]]:
    """The cells of every window, in the order :func:`_window_z` scores them."""
    out: list[tuple[Cell, ...]] = []
    for h, w in SHAPES:
        if h > side or w > side:
            continue
        for r in range(side - h + 1):
            for c in range(side - w + 1):
                out.append(tuple((r + i, c + j) for i in range(h) for j in range(w)))
    return out


def _runs(
    family: Sequence[RunSummary], current: RunSummary
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(n, c, live)``: every run's counts ``(J + 1, cells)``, candidate last, and the cells
    that every run has."""
    runs = [*family, current]
    n = np.stack([run.n.ravel() for run in runs]).astype(np.float64)
    c = np.stack([run.failures.ravel() for run in runs]).astype(np.float64)
    return n, c, np.asarray((n > 0).all(axis=0))


def _region_masks(regions: Sequence[frozenset[Cell]], side: int) -> np.ndarray:
    cells = [(i // side, i % side) for i in range(side * side)]
    return np.array([[cell in r for cell in cells] for r in regions], dtype=bool).reshape(
        len(regions), side * side
    )


def _check_family(current: RunSummary, family: Sequence[RunSummary]) -> None:
    if len(family) < 2:
        raise PbsInputError(
            f"a baseline family needs at least 2 runs of other checkpoints, got {len(family)}: "
            "give --pbs-baseline several report folders or store ids, or one for the "
            "two-sample gate"
        )
    for member in family:
        check_compatible(current, member)


def gate_against_family(
    current: RunSummary,
    family: Sequence[RunSummary],
    alpha: float = 0.05,
    replicates: int | None = None,
) -> FamilyGate:
    """Is ``current`` one more retrain of the family's recipe, or beyond retrain variation?

    Parameters
    ----------
    current
        The candidate's run.
    family
        Runs of ``J >= 2`` checkpoints of the same recipe (other training seeds).
    alpha
        Family-wise error level of the gate's tests.
    replicates
        Simulated families (default: enough for the smallest Holm level).

    Raises
    ------
    PbsInputError
        If the family has fewer than 2 runs or a run is not comparable.
    """
    _check_family(current, family)
    side = current.grid
    n, c, live = _runs(family, current)
    known = family_known_cells(family)
    regions = known_regions(known, side)
    masks = _region_masks(regions, side)
    replicates = replicates or permutations_for(2 + len(regions), alpha)
    fit = fit_family(n[:-1], c[:-1], side, live)
    model = fit_model(fit, float(n[:-1].mean()), side, live)
    seed = np.random.SeedSequence([current.run_seed or 0, len(family), FAMILY_STREAM])
    draws = simulate_family(model, n, side, replicates, np.random.default_rng(seed))
    observed = _window_z(n, c, side, live)
    null_max = _window_z(n[None], draws.astype(np.float64), side, live).max(axis=-1)
    scan_p = monte_carlo_p(null_max, float(observed.max()))
    region_p, fr_p = _rate_ps(family, current, live, masks)
    rates, fr = [_rate(run, live) for run in family], _rate(current, live)
    raw = [scan_p, *region_p, fr_p]
    levels = holm_levels(raw, alpha)
    changes = _changes(current, observed, null_max, levels[0], known)
    reasons = _family_reasons(changes, regions, raw, holm(raw), levels, (rates, fr), alpha)
    return FamilyGate(
        reasons=tuple(reasons),
        changes=tuple(changes),
        summary=_summary(reasons, rates, fr, scan_p, len(family)),
        model=model,
        dispersion=tuple(float(d) for d in fit.dispersion),
        fr_family=tuple(rates),
        fr=fr,
        scan_p=scan_p,
        fr_p=fr_p,
        region_p=tuple(region_p),
        replicates=replicates,
    )


def _changes(
    current: RunSummary,
    z: np.ndarray,
    null_max: np.ndarray,
    level: float | None,
    known: set[Cell],
) -> list[FamilyChange]:
    """Windows whose ``z`` is beyond the null maximum's ``1 - level`` quantile, grouped."""
    if level is None:
        return []
    critical = float(np.quantile(null_max, 1 - level))
    side = current.grid
    mask = np.zeros((side, side), dtype=bool)
    z_of: dict[Cell, float] = {}
    for cells, value in zip(_window_cells(side), z, strict=True):
        if value > critical:
            for cell in cells:
                mask[cell] = True
                z_of[cell] = max(z_of.get(cell, -np.inf), float(value))
    out = []
    for component in connected_regions(mask):
        group = frozenset(component)
        if group <= known:
            kind = "rise"
        elif group & known or any(
            (r + dr, cc + dc) in known
            for r, cc in group
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
        ):
            kind = "grew"
        else:
            kind = "new"
        ordered = tuple(sorted(group))
        out.append(
            FamilyChange(ordered, bounds_of(current, ordered), kind, max(z_of[x] for x in group))
        )
    return out


def _family_reasons(
    changes: Sequence[FamilyChange],
    regions: Sequence[frozenset[Cell]],
    raw: Sequence[float],
    adjusted: Sequence[float],
    levels: Sequence[float | None],
    rates: tuple[list[float], float],
    alpha: float,
) -> list[str]:
    words = {
        "new": "new blind spot beyond retrain variation",
        "grew": "blind spot grew beyond retrain variation",
        "rise": "failure rose inside the known blind spot beyond retrain variation",
    }
    reasons = [
        f"{words[ch.kind]}: cells {cells_text(ch.cells)}, {where_text(ch.bounds)} (window z = "
        f"{ch.z:.2f}; {FAMILY_SCAN_TEST}, p = {raw[0]:.3g}, Holm p = {adjusted[0]:.3g})"
        for ch in changes
    ]
    for index, region in enumerate(regions):
        if levels[1 + index] is not None and not any(ch.kind == "rise" for ch in changes):
            reasons.append(
                f"failure rose inside the known blind spot {cells_text(region)} beyond retrain "
                f"variation ({FAMILY_FR_TEST.replace('FR', 'rate')} there; Holm p = "
                f"{adjusted[1 + index]:.3g})"
            )
    family_rates, fr = rates
    if adjusted[-1] <= alpha:
        reasons.append(
            f"failure rate {fr:.3f} beyond the family's {min(family_rates):.3f}-"
            f"{max(family_rates):.3f} ({FAMILY_FR_TEST}, {len(family_rates) - 1} df; Holm p = "
            f"{adjusted[-1]:.3g} <= {alpha:g})"
        )
    return reasons


def _summary(
    reasons: Sequence[str], rates: list[float], fr: float, scan_p: float, size: int
) -> str:
    verdict = "beyond retrain variation" if reasons else "within retrain variation"
    return (
        f"{verdict} of a family of {size} checkpoints: FR {fr:.3f} (family "
        f"{min(rates):.3f}-{max(rates):.3f}), window scan p = {scan_p:.3g}"
    )
