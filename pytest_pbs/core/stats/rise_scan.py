"""Two-sample window scan: where did the current run fail more than its baseline, cell by cell?

The null is *the same policy*: in every cell the current run's failure probability is the
baseline's, whatever that probability is (cells may differ arbitrarily). Conditional on what
that null fixes, each cell's failures of the current run have a known law, independent across
cells:

- **independent runs**: the cell's failures of both runs together are fixed, and permuting
  the run labels of the cell's rollouts makes the current run's share hypergeometric,
  ``O ~ Hypergeom(n_before + n_after, c_before + c_after, n_after)``;
- **paired runs** (same positions and rollout seeds): the discordant pairs ``d`` are fixed,
  and swapping the two outcomes of a pair makes the current run's share binomial,
  ``O = worse ~ Bin(d, 1/2)``.

Each cell's score is ``u = O - E[O]`` with null variance ``v``. A set of cells ``A`` against
the rest ``B`` of the scanned cells is scored by the standardised contrast

    z(A) = (V_B U_A - V_A U_B) / sqrt(V_A V_B (V_A + V_B))

(``U``, ``V`` sums of ``u``, ``v``; the difference of the two score estimates of a rise,
``U_A / V_A - U_B / V_B``, over its null standard error), so a run worse by the same amount
everywhere does not score as a blind spot. Null values of any statistic come from drawing
every cell's ``O`` from its law (:meth:`CellScores.draw`): exact Monte Carlo tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.stats.selection import block_sums, summed_area, window_cells, window_shapes

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolGrid = npt.NDArray[np.bool_]

#: Relative tolerance for ties between a null statistic and the observed one (counted ">=").
_TIE_TOLERANCE = 1e-9
#: Variances below this count as zero (a cell or set without evidence).
_TINY = 1e-12


@dataclass(frozen=True)
class CellScores:
    """Per-cell two-sample evidence of a rise of the current run over the baseline.

    Attributes
    ----------
    observed : numpy.ndarray
        ``N x N`` current-run failures ``O`` (paired: worse pairs).
    mean, variance : numpy.ndarray
        Their null mean and variance per cell (0 where the null fixes ``O``).
    paired : bool
        Whether the law is the paired one (binomial on discordant pairs).
    law : tuple of numpy.ndarray
        Paired: ``(d,)``; independent: ``(failures, successes, n_after)`` of the pooled cell.
    """

    observed: IntArray
    mean: FloatArray
    variance: FloatArray
    paired: bool
    law: tuple[IntArray, ...]

    @property
    def score(self) -> FloatArray:
        """Observed ``u = O - E[O]`` per cell."""
        return np.asarray(self.observed - self.mean, dtype=np.float64)

    def draw(self, size: int, rng: np.random.Generator) -> IntArray:
        """``size`` null draws of ``O``: ``(size, N, N)``."""
        shape = (size, *self.observed.shape)
        if self.paired:
            (pairs,) = self.law
            return np.asarray(rng.binomial(pairs, 0.5, size=shape), dtype=np.int64)
        failures, successes, n_after = self.law
        live = self.variance > _TINY
        good = np.where(live, failures, 1)
        bad = np.where(live, successes, 1)
        sample = np.where(live, n_after, 1)
        drawn = rng.hypergeometric(good, bad, sample, size=shape)
        return np.where(live, drawn, self.observed).astype(np.int64)


def independent_scores(
    n_before: npt.ArrayLike,
    failures_before: npt.ArrayLike,
    n_after: npt.ArrayLike,
    failures_after: npt.ArrayLike,
) -> CellScores:
    """Scores of two independent runs: the current run's failures given each cell's margins."""
    nb = np.asarray(n_before, dtype=np.int64)
    cb = np.asarray(failures_before, dtype=np.int64)
    na = np.asarray(n_after, dtype=np.int64)
    ca = np.asarray(failures_after, dtype=np.int64)
    total = nb + na
    failed = cb + ca
    safe = np.maximum(total, 2).astype(np.float64)
    mean = np.where(total > 0, failed * na / np.maximum(total, 1), 0.0)
    variance = failed * (total - failed) * na * nb / (safe * safe * (safe - 1.0))
    variance = np.where((nb > 0) & (na > 0) & (total >= 2), variance, 0.0)
    return CellScores(
        observed=ca,
        mean=np.asarray(mean, dtype=np.float64),
        variance=np.asarray(variance, dtype=np.float64),
        paired=False,
        law=(failed, total - failed, na),
    )


def paired_scores(worse: npt.ArrayLike, better: npt.ArrayLike) -> CellScores:
    """Scores of two paired runs: worse pairs among each cell's discordant pairs."""
    w = np.asarray(worse, dtype=np.int64)
    d = w + np.asarray(better, dtype=np.int64)
    return CellScores(
        observed=w,
        mean=d / 2.0,
        variance=d / 4.0,
        paired=True,
        law=(d,),
    )


def contrast_z(
    u_in: npt.ArrayLike, v_in: npt.ArrayLike, u_rest: npt.ArrayLike, v_rest: npt.ArrayLike
) -> FloatArray:
    """``z`` of a larger rise inside than in the rest (module docstring); broadcasts.

    With no evidence in the rest it is the plain ``U_A / sqrt(V_A)``; with none inside, 0.
    """
    ui, vi = np.asarray(u_in, dtype=np.float64), np.asarray(v_in, dtype=np.float64)
    ur, vr = np.asarray(u_rest, dtype=np.float64), np.asarray(v_rest, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        both = (vr * ui - vi * ur) / np.sqrt(vi * vr * (vi + vr))
        alone = ui / np.sqrt(vi)
    z = np.where(vr > _TINY, both, alone)
    return np.asarray(np.where(vi > _TINY, z, 0.0), dtype=np.float64)


def monte_carlo_p(null: FloatArray, observed: float) -> float:
    """``(1 + #{null >= observed}) / (R + 1)``, ties within a relative tolerance counted."""
    threshold = observed - _TIE_TOLERANCE * max(1.0, abs(observed))
    return float((1 + np.count_nonzero(null >= threshold)) / (null.size + 1))


def set_contrast_p(
    scores: CellScores, draws: IntArray, inside: BoolGrid, rest: BoolGrid
) -> tuple[float, float]:
    """``(z, p)``: the contrast of the cells ``inside`` against ``rest`` and its Monte Carlo
    p-value over the null ``draws`` (``(R, N, N)`` from :meth:`CellScores.draw`)."""
    u = scores.score
    v = scores.variance
    z = float(contrast_z(u[inside].sum(), v[inside].sum(), u[rest].sum(), v[rest].sum()))
    null_u = draws - scores.mean[None]
    null_z = contrast_z(
        null_u[:, inside].sum(axis=1), v[inside].sum(), null_u[:, rest].sum(axis=1), v[rest].sum()
    )
    if v[inside].sum() <= _TINY:
        return 0.0, 1.0
    return z, monte_carlo_p(null_z, z)


@dataclass(frozen=True)
class RiseWindow:
    """A window the two-sample scan accepted.

    Attributes
    ----------
    row, col, height, width : int
        Lower-left cell and size.
    z : float
        Its contrast against the rest of the scanned cells.
    p_value : float
        Monte Carlo p-value of the step that accepted it (against that step's maxima).
    """

    row: int
    col: int
    height: int
    width: int
    z: float
    p_value: float

    def cells(self) -> list[tuple[int, int]]:
        """The window's cells in row-major order."""
        return window_cells(self.row, self.col, self.height, self.width)


@dataclass(frozen=True)
class RiseScan:
    """Result of :func:`rise_scan`.

    Attributes
    ----------
    p_value : float
        p-value of the first step (the largest window contrast against its null maxima).
    max_z : float
        Largest window contrast of the first step.
    accepted : tuple of RiseWindow
        Windows accepted at ``level``, in the order found.
    permutations : int
        Null draws ``R``.
    """

    p_value: float
    max_z: float
    accepted: tuple[RiseWindow, ...]
    permutations: int


def window_contrasts(
    u: FloatArray, variance: FloatArray, gone: BoolGrid, max_window: int
) -> tuple[IntArray, FloatArray]:
    """Every scored window's contrast: ``(shapes (n_windows, 4), z (..., n_windows))``.

    ``u`` is ``(..., N, N)``; windows holding a ``gone`` cell or no evidence score ``-inf``.
    """
    n = gone.shape[0]
    live = ~gone
    u_live = np.where(live, u, 0.0)
    v_live = np.where(live, variance, 0.0)
    u_total = u_live.sum(axis=(-2, -1))[..., None, None]
    v_total = float(v_live.sum())
    table_u = summed_area(u_live, np.float64)
    table_v = summed_area(v_live, np.float64)
    table_gone = summed_area(gone, np.float64)
    shapes: list[IntArray] = []
    values: list[FloatArray] = []
    for h, w in window_shapes(n, max_window):
        u_in = block_sums(table_u, h, w)
        v_in = block_sums(table_v, h, w)
        blocked = block_sums(table_gone, h, w) > 0
        z = contrast_z(u_in, v_in, u_total - u_in, v_total - v_in)
        z = np.where(blocked | (v_in <= _TINY), -np.inf, z)
        values.append(z.reshape(*z.shape[:-2], -1))
        rows, cols = np.meshgrid(np.arange(n - h + 1), np.arange(n - w + 1), indexing="ij")
        shapes.append(
            np.stack([rows.ravel(), cols.ravel(), np.full(rows.size, h), np.full(rows.size, w)], 1)
        )
    return np.concatenate(shapes).astype(np.int64), np.concatenate(values, axis=-1)


def rise_scan(
    scores: CellScores,
    draws: IntArray,
    excluded: BoolGrid,
    *,
    max_window: int = 3,
    level: float | None = None,
    max_steps: int = 16,
    fall: bool = False,
) -> RiseScan:
    """Scan windows outside ``excluded`` for a rise of the current run over the baseline.

    Step 1 scores every window free of excluded cells by its contrast against the other
    scanned cells (:func:`contrast_z`) and compares the largest with the largest of every
    null draw. While a step's p-value is ``<= level``, its window is accepted, its cells leave
    the scanned set and the rest is scanned again against the same draws (each step is an
    exact test of "no rise in the cells still scanned": the draws of those cells do not depend
    on the cells removed). ``level=None`` computes step 1 only.

    Parameters
    ----------
    scores
        Per-cell evidence (:func:`independent_scores` or :func:`paired_scores`).
    draws
        ``(R, N, N)`` null draws of ``O`` (:meth:`CellScores.draw`), ``R >= 1``.
    excluded
        Cells never scanned (the baseline's known blind spots).
    max_window
        Largest window side ``W``.
    level
        Acceptance level of every step.
    max_steps
        Most windows accepted.
    fall
        Scan for a fall instead (the baseline failing more), every score negated.
    """
    gone = np.asarray(excluded, dtype=bool).copy()
    sign = -1.0 if fall else 1.0
    observed_u = sign * scores.score
    null_u = sign * (draws - scores.mean[None])
    accepted: list[RiseWindow] = []
    first_p, first_z = 1.0, 0.0
    for step in range(max_steps):
        shapes, observed = window_contrasts(observed_u, scores.variance, gone, max_window)
        if observed.size == 0 or not np.isfinite(observed.max()):
            break
        best = int(np.argmax(observed))
        value = float(observed[best])
        null = window_contrasts(null_u, scores.variance, gone, max_window)[1].max(axis=1)
        p_value = monte_carlo_p(null, value)
        if step == 0:
            first_p, first_z = p_value, value
        if level is None or p_value > level:
            break
        r, c, h, w = (int(v) for v in shapes[best])
        accepted.append(RiseWindow(r, c, h, w, value, p_value))
        gone[r : r + h, c : c + w] = True
    return RiseScan(first_p, first_z, tuple(accepted), int(draws.shape[0]))


def permutations_for(family_size: int, alpha: float, least: int = 999) -> int:
    """Null draws ``R`` for a family of Monte Carlo tests under Holm at ``alpha``.

    The smallest Holm level is ``alpha / m``; a Monte Carlo p-value is at least
    ``1 / (R + 1)``, so ``R + 1 >= m / alpha`` is needed for any test to be able to reject, and
    20 times that gives the p-value room to resolve its level. At least ``least``.
    """
    return max(least, math.ceil(20 * family_size / alpha) - 1)
