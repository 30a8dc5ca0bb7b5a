"""The synthetic pairs of runs the gate benchmarks draw (test doubles: Bernoulli outcomes from a
known failure field), analysed with the product code into report dicts.

A *case* says how a pair is drawn: the grid, rollouts per cell ``K``, the baseline's failure
field, the candidate's, which cells either run lacks, and whether the two runs share their run
seed (then the candidate reuses the baseline's outcome noise with probability ``coupling``,
a stand-in for how much a simulator repeats itself: 1 gives identical outcomes wherever the
failure probability did not change). Used by ``gate_calibration.py`` and ``gate_family.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.report.json_report import report_dict

RULES = ("significant", "top:7", "kneedle", "mixture")
BASE = 0.15
KNOWN_RATE = 0.55

Field = np.ndarray
Cell = tuple[int, int]


def grid_of(n: int) -> Grid:
    """The unit-square grid of side ``n``."""
    return Grid(Workspace(0.0, 1.0, 0.0, 1.0), n)


def spot(n: int, corner: Cell, size: tuple[int, int], rate: float, base: float = BASE) -> Field:
    """A field at ``base`` with a ``size`` rectangle at ``rate`` whose lower-left cell is
    ``corner``."""
    out = np.full((n, n), base)
    (r, c), (h, w) = corner, size
    out[r : r + h, c : c + w] = rate
    return out


def known_field(n: int = 7) -> Field:
    """The reference field: base 0.15, a known blind spot of side ``2 n / 7`` at 0.55 whose
    lower-left cell is ``(n / 7, n / 7)``."""
    side = max(1, round(2 * n / 7))
    start = max(0, round(n / 7))
    return spot(n, (start, start), (side, side), KNOWN_RATE)


@dataclass(frozen=True)
class Pair:
    """One drawn pair: the fields and what each run lacks (``True`` = cell not run)."""

    before: Field
    after: Field
    missing_before: np.ndarray | None = None
    missing_after: np.ndarray | None = None
    watch: frozenset[Cell] = frozenset()


@dataclass(frozen=True)
class Case:
    """A calibration case.

    Attributes
    ----------
    name : str
        As printed.
    target : str
        What the gate must do (``"<= alpha"`` for a null, ``">= 0.90"`` for power...).
    draw : callable
        ``rng -> Pair``.
    n, k : int
        Grid side and rollouts per cell.
    coupling : float or None
        ``None``: independent run seeds; else the same run seed and this coupling.
    null : bool
        Whether the same-policy false-alarm bound applies.
    expect : str
        The status a correct verdict names (``"new"``, ``"grew"``, ``"rise"``, ``"global"``,
        ``"moved"``), counted beside the failure rate; empty for a null.
    """

    name: str
    target: str
    draw: Callable[[np.random.Generator], Pair]
    n: int = 7
    k: int = 20
    coupling: float | None = None
    null: bool = True
    expect: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Draws:
    """One run's rollouts: per-rollout cell, position and outcome noise (row-major, then k)."""

    cells: np.ndarray
    x: np.ndarray
    y: np.ndarray
    noise: np.ndarray


def synthetic_draws(rng: np.random.Generator, n: int, k: int) -> Draws:
    """Test double: ``k`` uniform positions per cell and their outcome noise."""
    cells = np.repeat(np.arange(n * n), k)
    rows, cols = np.divmod(cells, n)
    return Draws(
        cells,
        (cols + rng.random(cells.size)) / n,
        (rows + rng.random(cells.size)) / n,
        rng.random(cells.size),
    )


def coupled(draws: Draws, coupling: float, rng: np.random.Generator) -> Draws:
    """The same positions, the noise kept with probability ``coupling`` (else fresh)."""
    keep = rng.random(draws.noise.size) < coupling
    fresh = rng.random(draws.noise.size)
    return Draws(draws.cells, draws.x, draws.y, np.where(keep, draws.noise, fresh))


def synthetic_records(
    draws: Draws, truth: Field, run_seed: int, k: int, missing: np.ndarray | None = None
) -> list[RolloutRecord]:
    """Records of one run: ``failed = noise < truth[cell]``; rollout seeds from (seed, cell, k);
    no rollout in the ``missing`` cells."""
    n = truth.shape[0]
    failed = draws.noise < truth.ravel()[draws.cells]
    ks = np.tile(np.arange(k), n * n)
    keep = np.ones(draws.cells.size, dtype=bool)
    if missing is not None:
        keep = ~missing.ravel()[draws.cells]
    return [
        RolloutRecord(
            x=float(x),
            y=float(y),
            failed=bool(f),
            seed=run_seed * 1_000_000 + int(cell) * k + int(kk),
            cell=(int(cell) // n, int(cell) % n),
            k=int(kk),
        )
        for x, y, f, cell, kk, ok in zip(
            draws.x, draws.y, failed, draws.cells, ks, keep, strict=True
        )
        if ok
    ]


def reports(
    records: list[RolloutRecord], grid: Grid, seed: int, permutations: int, rules: tuple[str, ...]
) -> dict[str, dict[str, Any]]:
    """The report dict of one run under each rule. ``top:M`` and ``kneedle`` take the scan block
    of the same run analysed under ``significant`` (the scan does not depend on the rule)."""
    full = report_dict(
        analyze(records, grid, select="significant", seed=seed, permutations=permutations)
    )
    out: dict[str, dict[str, Any]] = {"significant": full}
    for rule in rules:
        if rule.startswith("top:") or rule == "kneedle":
            cheap = report_dict(analyze(records, grid, select=rule, seed=seed, permutations=0))
            for key in ("scan_p", "scan", "max_window", "power", "status"):
                if key in full:
                    cheap[key] = full[key]
            out[rule] = cheap
        elif rule != "significant":  # mixture, subset, margin:D run the scan themselves
            out[rule] = report_dict(
                analyze(records, grid, select=rule, seed=seed, permutations=permutations)
            )
    return out


def run_pair(
    case: Case,
    pair: Pair,
    index: int,
    rng: np.random.Generator,
    permutations: int,
    rules: tuple[str, ...] = RULES,
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """Both runs of one pair as report dicts per rule: ``(baseline, candidate)``."""
    grid = grid_of(case.n)
    base_seed = 2 * index + 1
    cand_seed = base_seed if case.coupling is not None else 2 * index + 2
    base_draws = synthetic_draws(rng, case.n, case.k)
    if case.coupling is not None:
        cand_draws = coupled(base_draws, case.coupling, rng)
    else:
        cand_draws = synthetic_draws(rng, case.n, case.k)
    before = synthetic_records(base_draws, pair.before, base_seed, case.k, pair.missing_before)
    after = synthetic_records(cand_draws, pair.after, cand_seed, case.k, pair.missing_after)
    return (
        reports(before, grid, base_seed, permutations, rules),
        reports(after, grid, cand_seed, permutations, rules),
    )
