"""Per-cell comparison of two runs (``pytest-pbs compare``): which cells' failure rate rose."""

from __future__ import annotations

from dataclasses import dataclass

from pytest_pbs.core.gate.runs import Cell, Pairing, RunSummary, check_compatible, pair_runs
from pytest_pbs.core.stats.multiple_testing import CORRECTIONS, adjust, tarone_family
from pytest_pbs.core.stats.two_sample import (
    INDEPENDENT_CELL_TEST,
    PAIRED_CELL_TEST,
    rise_min_p,
    rise_p_value,
    sign_test_p,
)
from pytest_pbs.errors import PbsInputError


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


def _cell_p_values(
    before: RunSummary, after: RunSummary, pairing: Pairing | None, cells: list[Cell]
) -> tuple[list[float], list[float]]:
    """Each cell's one-sided p-value of a rise and the smallest p-value its margins allow."""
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
    return raw, least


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
    raw, least = _cell_p_values(before, after, pairing, cells)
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
