"""Early decision: the window scan as a group-sequential test (``--pbs-early-stop``).

The run is cut into ``J`` stages (looks): stage ``j`` gives every cell its rollouts
``k_{j-1} <= k < k_j`` (``k_j = ceil(j K / J)``), so every cell has its first ``k_j``
rollouts before any cell gets more. After each stage the scan statistic ``T_j`` (the largest
window LLR over the rollouts of stages ``1..j``, as in
:func:`~pytest_pbs.core.stats.selection.window_llrs`) meets two boundaries:

- **Reject (FAIL) when ``T_j > a_j``**, an alpha-spending boundary calibrated by permutation.
  Under the null (failure labels exchangeable within each stage) the labels of stage ``i``
  are permuted among its own rollouts, ``R`` times, each stage from its own seeded stream, so
  the permuted paths of stages ``1..j`` are the same from whichever look one computes them.
  Of the ``R + 1`` paths (the observed one among them) at most ``floor(alpha(t_j) (R + 1))``
  may be rejected by look ``j`` (``t_j = k_j / K``): with ``D`` permuted paths stopped at
  earlier looks, ``a_j`` is the ``(floor(alpha(t_j) (R + 1)) - D)``-th largest running
  permuted value, and the paths at and above it stop whether or not the observed one crossed
  (its slot is spent), which is the symmetric rule over all ``R + 1`` paths seen from the
  observed one: by exchangeability it rejects by look ``j`` with probability at most
  ``alpha(t_j)``. With one look this is the fixed-sample rule
  ``(1 + #{T* >= T}) / (R + 1) <= alpha``. The spending function is Pocock-type by default
  (``alpha ln(1 + (e - 1) t)``, Lan & DeMets), which spends early, or O'Brien-Fleming-type
  (``2 - 2 Phi(z_{1-alpha/2} / sqrt t)``). The rejection boundaries ignore the acceptance
  boundary (*non-binding* futility), so the false-alarm rate stays ``<= alpha`` whatever the
  acceptance rule does.
- **Accept (PASS)** against a family of blind spots: one square of side ``1 .. W`` at a
  uniformly drawn position, a single cell ``cell_rise`` and a larger square ``rise`` above a
  common background rate (any rate). The default ``calibrated`` acceptance
  (:mod:`pytest_pbs.core.stats.calibrated`) compares the family's likelihood ratio given the
  stage totals with ``M`` histories simulated from the family given the same totals, by the
  rule of ``a_j`` from below with ``floor(beta(t_j) (M + 1))`` of ``M + 1`` histories allowed
  to pass by look ``j``: a spot of the family passes early with probability ``<= beta`` for
  every background rate and rise. ``conditional`` (:mod:`pytest_pbs.core.stats.acceptance`)
  bounds the same family by Ville's inequality instead (no simulation, more conservative);
  ``mixture`` (a 2x2 spot, the pooled rate plugged in) and ``scan`` (``b_j`` on ``T_j`` from
  paths simulated at the pooled rate) are the designs before, kept for comparison; neither
  holds its bound off the case it was designed on. Acceptance ignores rejection's boundaries.

At the last look ``a_J`` decides alone. Everything is a pure function of the per-stage counts
and the run seed, so the decision does not depend on ``-n`` or test order.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import numpy.typing as npt
from scipy.stats import norm

from pytest_pbs.core.stats.acceptance import (
    DEFAULT_CELL_RISE,
    acceptance_llr,
    design_shapes,
    interval_level,
    ville_beta,
)
from pytest_pbs.core.stats.calibrated import calibrated_acceptance
from pytest_pbs.core.stats.llr import scan_llr
from pytest_pbs.core.stats.selection import (
    block_sums,
    permuted_cell_failures,
    summed_area,
    window_llrs,
    window_shapes,
)

#: Second entropy word of the per-stage permutation streams (third word: the stage).
EARLY_STOP_STREAM = 0xE5
#: Second entropy word of the design-alternative maps of the acceptance boundary.
ALTERNATIVE_STREAM = 0xE6
#: Default number of stages.
DEFAULT_STAGES = 10
#: Default design rise of the acceptance boundary: a 2x2 blind spot this much above the rest.
DEFAULT_RISE = 0.3
#: Default total probability of early acceptance allowed against the design alternative.
DEFAULT_BETA = 0.04
#: Default acceptance (see :mod:`pytest_pbs.core.stats.calibrated`).
DEFAULT_ACCEPTANCE = "calibrated"
#: Default number of histories the ``calibrated`` acceptance simulates per shape.
DEFAULT_PATHS = 399
SPENDING = ("pocock", "obf")
#: ``calibrated``: the family's conditional likelihood ratio against histories simulated from
#: the family given the stage totals (the default); ``conditional``: the same family by
#: Ville's inequality (before); ``mixture``: the 2x2 design's plug-in likelihood ratio;
#: ``scan``: on ``T_j``.
ACCEPTANCE = ("calibrated", "conditional", "mixture", "scan")
_TIE = 1e-9


def alpha_spent(t: float, alpha: float, spending: str = "pocock") -> float:
    """Cumulative alpha spent by information fraction ``t`` in ``[0, 1]`` (Lan-DeMets).

    ``pocock``: ``alpha ln(1 + (e - 1) t)``; ``obf``: ``2 - 2 Phi(z_{1 - alpha/2} / sqrt t)``.
    Both equal ``alpha`` at ``t = 1``.
    """
    if t <= 0:
        return 0.0
    if t >= 1:
        return alpha
    if spending == "pocock":
        return alpha * math.log(1.0 + (math.e - 1.0) * t)
    if spending == "obf":
        return float(2.0 - 2.0 * norm.cdf(norm.ppf(1.0 - alpha / 2.0) / math.sqrt(t)))
    raise ValueError(f"unknown spending function {spending!r}; use one of {SPENDING}")


def stage_bounds(k: int, stages: int) -> list[tuple[int, int]]:
    """``[(k_start, k_end), ...]``: the rollout indices each stage gives every cell.

    ``k_j = ceil(j K / J)``; stages that would be empty (``J > K``) are dropped.
    """
    ends = sorted({math.ceil(j * k / stages) for j in range(1, stages + 1)})
    starts = [0, *ends[:-1]]
    return [(a, b) for a, b in zip(starts, ends, strict=True) if b > a]


@dataclass(frozen=True)
class SequentialDesign:
    """The group-sequential scan's settings.

    Attributes
    ----------
    stages : int
        Number of looks ``J`` (after :func:`stage_bounds`).
    k : int
        Full budget per cell ``K``.
    alpha : float
        Family-wise false-alarm level over all looks.
    permutations : int
        Permuted paths ``R``.
    max_window : int
        Largest window side of the scan.
    spending : str
        ``pocock`` or ``obf``.
    rise : float
        Additive rise of the acceptance family's squares of side 2 and more.
    beta : float
        Total early-acceptance probability allowed against the design alternative (0: never
        accept before the last look).
    alternatives : int
        Histories simulated per shape of the family by the ``calibrated`` acceptance
        (``M``), or maps drawn under the design alternative at each look to place the
        ``scan`` acceptance boundary (``conditional`` and ``mixture`` need none).
    acceptance : str
        ``calibrated``: pass when the family's conditional likelihood ratio falls below the
        boundary placed on histories simulated from the family given the stage totals
        (:func:`~pytest_pbs.core.stats.calibrated.calibrated_acceptance`);
        ``conditional``: pass when :func:`~pytest_pbs.core.stats.acceptance.acceptance_llr`
        ``< ln beta`` (Ville's inequality, for every square of the family);
        ``mixture``: pass when :func:`mixture_llr` ``< ln beta`` (the plug-in design before);
        ``scan``: pass when ``T_j`` is below a beta-spending boundary placed on simulated
        design-alternative paths.
    cell_rise : float
        Additive rise of the family's single-cell blind spot (0: no single cell).
    """

    stages: int
    k: int
    alpha: float
    permutations: int
    max_window: int = 3
    spending: str = "pocock"
    rise: float = DEFAULT_RISE
    beta: float = DEFAULT_BETA
    alternatives: int = DEFAULT_PATHS
    acceptance: str = DEFAULT_ACCEPTANCE
    cell_rise: float = DEFAULT_CELL_RISE

    @property
    def bounds(self) -> list[tuple[int, int]]:
        """Rollout indices of each stage (see :func:`stage_bounds`)."""
        return stage_bounds(self.k, self.stages)


@dataclass(frozen=True)
class Look:
    """One interim analysis.

    Attributes
    ----------
    stage : int
        1-based look.
    k_per_cell : int
        Rollouts per cell planned through this look (``k_j``).
    n_rollouts : int
        Rollouts with an outcome through this look.
    statistic : float
        ``T_j``, the largest window LLR.
    reject_boundary : float
        ``a_j`` (``inf``: no rejection possible at this look).
    accept_boundary : float
        ``b_j`` (``-inf``: no acceptance possible).
    alpha_spent : float
        Cumulative alpha spent by this look.
    decision : str
        ``"fail"``, ``"pass"`` or ``"continue"``.
    accept_statistic : float
        The statistic the acceptance boundary is compared with (``T_j`` itself for the
        ``scan`` acceptance, :func:`mixture_llr` for ``mixture``).
    """

    stage: int
    k_per_cell: int
    n_rollouts: int
    statistic: float
    reject_boundary: float
    accept_boundary: float
    alpha_spent: float
    decision: str
    accept_statistic: float = float("nan")


def acceptance_family(design: SequentialDesign, n: int | None = None) -> list[tuple[int, float]]:
    """``(side, rise)`` of the squares the ``calibrated`` and ``conditional`` acceptances cover
    (all sides up to ``max_window`` when the grid side ``n`` is not given; sides below ``n``
    otherwise)."""
    if design.acceptance not in ("calibrated", "conditional"):
        return [(min(2, design.max_window), design.rise)]
    side = n if n is not None else design.max_window + 1
    return design_shapes(side, design.max_window, design.rise, design.cell_rise)


def _stage_rng(seed: int, stage: int, stream: int = EARLY_STOP_STREAM) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream, stage]))


def batch_maxima(
    failures: npt.NDArray[np.int64], counts: npt.NDArray[np.int64], max_window: int
) -> npt.NDArray[np.float64]:
    """Largest window LLR of each failure map ``failures[m]`` (``(M, n, n)``) on ``counts``."""
    n = counts.shape[0]
    n_total = float(counts.sum())
    c_total = failures.reshape(failures.shape[0], -1).sum(axis=1).astype(np.float64)
    tn, tc = summed_area(counts), summed_area(failures)
    best = np.zeros(failures.shape[0])
    for h, w in window_shapes(n, max_window):
        n_in = block_sums(tn, h, w).astype(np.float64)[None]
        c_in = block_sums(tc, h, w)
        llr = scan_llr(c_in, n_in, c_total[:, None, None], n_total)
        best = np.maximum(best, llr.reshape(failures.shape[0], -1).max(axis=1))
    return best


def _common_total_maxima(
    failures: npt.NDArray[np.int64], counts: npt.NDArray[np.int64], max_window: int
) -> npt.NDArray[np.float64]:
    """:func:`batch_maxima` for maps that share one failure total (permutations): the window
    LLRs come from a table by (window size, failures inside), computed once per shape."""
    n = counts.shape[0]
    n_total = float(counts.sum())
    c_total = int(failures[0].sum()) if failures.shape[0] else 0
    tn, tc = summed_area(counts), summed_area(failures)
    best = np.zeros(failures.shape[0])
    k = np.arange(c_total + 1, dtype=np.float64)[None, :]
    for h, w in window_shapes(n, max_window):
        n_in = block_sums(tn, h, w)
        sizes, index = np.unique(n_in, return_inverse=True)
        table = scan_llr(k, sizes[:, None].astype(np.float64), float(c_total), n_total)
        table = np.where(k > sizes[:, None], 0.0, table)
        llr = table[index.reshape(n_in.shape)[None], block_sums(tc, h, w)]
        best = np.maximum(best, llr.reshape(failures.shape[0], -1).max(axis=1))
    return best


def mixture_llr(
    failures: npt.NDArray[np.int64], counts: npt.NDArray[np.int64], rise: float, side: int
) -> npt.NDArray[np.float64]:
    """Log likelihood ratio of a ``side x side`` blind spot ``+rise`` at an unknown position.

    For each map ``failures[m]`` (``(M, n, n)``) on ``counts``, with ``p`` its pooled failure
    rate: the log of the mean, over every ``side x side`` window ``w``, of the likelihood
    ratio of "the cells of ``w`` fail at ``p + rise``, the others at ``p``" against "every
    cell fails at ``p``". With the position uniform over the windows this is the
    Neyman-Pearson statistic of the design alternative against a flat field: small values
    speak for the flat field.

    Parameters
    ----------
    failures
        Failure maps, ``(M, n, n)``.
    counts
        Rollouts per cell, ``(n, n)``.
    rise
        The blind spot's excess failure rate.
    side
        The blind spot's side in cells.

    Returns
    -------
    numpy.ndarray
        ``(M,)`` log likelihood ratios (``0`` when ``counts`` is empty).
    """
    m = failures.shape[0]
    n_total = float(counts.sum())
    if n_total <= 0:
        return np.zeros(m)
    c_total = failures.reshape(m, -1).sum(axis=1).astype(np.float64)
    p = (c_total / n_total)[:, None, None]
    q = np.minimum(p + rise, 1.0 - 1e-12)
    n_in = block_sums(summed_area(counts), side, side).astype(np.float64)[None]
    c_in = block_sums(summed_area(failures), side, side).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        hits = np.where(c_in > 0, c_in * np.log(q / p), 0.0)
    terms = hits + (n_in - c_in) * np.log((1.0 - q) / (1.0 - np.minimum(p, 1.0 - 1e-12)))
    terms = terms.reshape(m, -1)
    top = terms.max(axis=1, keepdims=True)
    return np.asarray(top[:, 0] + np.log(np.exp(terms - top).mean(axis=1)), dtype=np.float64)


@dataclass
class _Alternatives:
    """The design alternative's simulated paths of the ``scan`` acceptance, look to look."""

    rows: npt.NDArray[np.int64]
    cols: npt.NDArray[np.int64]
    side: int
    failures: npt.NDArray[np.int64]
    running: npt.NDArray[np.bool_]
    accepted: int = 0

    @classmethod
    def start(cls, n: int, design: SequentialDesign, seed: int) -> _Alternatives:
        m = design.alternatives
        side = min(2, design.max_window, n)
        where = _stage_rng(seed, 0, ALTERNATIVE_STREAM)
        return cls(
            rows=where.integers(0, n - side + 1, m),
            cols=where.integers(0, n - side + 1, m),
            side=side,
            failures=np.zeros((m, n, n), dtype=np.int64),
            running=np.ones(m, dtype=bool),
        )

    def add_stage(
        self, counts: npt.NDArray[np.int64], p: float, rise: float, rng: np.random.Generator
    ) -> None:
        """This stage's failures of every path: rate ``p`` (the pooled FR at this look), the
        path's window at ``p + rise``."""
        m, n = self.failures.shape[0], counts.shape[0]
        rates = np.full((m, n, n), min(max(p, 0.0), 1.0))
        for dr in range(self.side):
            for dc in range(self.side):
                rates[np.arange(m), self.rows + dr, self.cols + dc] = min(1.0, p + rise)
        self.failures += rng.binomial(np.broadcast_to(counts, rates.shape), rates)


def _above(values: npt.NDArray[np.float64], boundary: float) -> npt.NDArray[np.bool_]:
    """``values > boundary`` with ties within a relative ``1e-9`` counted as not above."""
    if boundary == float("-inf"):
        return np.ones(values.shape, dtype=bool)
    if boundary == float("inf"):
        return np.zeros(values.shape, dtype=bool)
    return np.asarray(values > boundary + _TIE * max(1.0, abs(boundary)))


def _most_extreme(
    values: npt.NDArray[np.float64], running: npt.NDArray[np.bool_], allowed: int, largest: bool
) -> tuple[float, npt.NDArray[np.bool_]]:
    """The boundary at the ``allowed + 1``-th most extreme running value, and exactly those
    ``allowed + 1`` paths (ties broken by index): ``allowed`` of the simulated paths plus the
    observed path's slot stop here, whether the observed path crossed or not.

    With fewer running paths than ``allowed + 1`` the boundary is ``-inf`` (``largest``) or
    ``inf`` and every running path stops.
    """
    index = np.flatnonzero(running)
    chosen = np.zeros(values.shape, dtype=bool)
    if allowed >= index.size:
        chosen[index] = True
        return (float("-inf") if largest else float("inf")), chosen
    order = index[np.argsort(-values[index] if largest else values[index], kind="stable")]
    chosen[order[: allowed + 1]] = True
    return float(values[order[allowed]]), chosen


def _below(values: npt.NDArray[np.float64], boundary: float) -> npt.NDArray[np.bool_]:
    """``values < boundary`` with ties within a relative ``1e-9`` counted as not below."""
    if boundary == float("inf"):
        return np.ones(values.shape, dtype=bool)
    if boundary == float("-inf"):
        return np.zeros(values.shape, dtype=bool)
    return np.asarray(values < boundary - _TIE * max(1.0, abs(boundary)))


@dataclass
class PermutationSpending:
    """The rejection side of a group-sequential permutation test, look to look.

    Alpha is spent over the looks on ``R`` simulated null paths: at each look the ``allowed +
    1`` most extreme paths still running stop (``allowed`` of them plus the observed path's
    slot), so that over all looks at most ``spent(1) * (R + 1)`` slots reject. Shared by
    :func:`sequential_looks` and the early decision against a baseline
    (:func:`~pytest_pbs.core.stats.baseline_sequential.baseline_looks`).
    """

    alpha: float
    spending: str
    permutations: int
    rejected: npt.NDArray[np.bool_]

    @classmethod
    def start(cls, alpha: float, spending: str, permutations: int) -> PermutationSpending:
        """No path stopped yet."""
        return cls(alpha, spending, permutations, np.zeros(permutations, dtype=bool))

    def look(
        self, t: float, last: bool, null_paths: Callable[[], npt.NDArray[np.float64]]
    ) -> tuple[float, float]:
        """``(alpha spent, reject boundary)`` at information fraction ``t``.

        ``null_paths()`` gives the simulated paths' statistics at this look; it is called only
        when a boundary is placed (the boundary is ``inf`` while nothing may be spent yet).
        """
        spent = alpha_spent(1.0 if last else t, self.alpha, self.spending)
        allowed = math.floor(spent * (self.permutations + 1) + 1e-9) - 1
        allowed -= int(self.rejected.sum())
        if self.permutations <= 0 or allowed < 0:
            return spent, float("inf")
        boundary, newly = _most_extreme(null_paths(), ~self.rejected, allowed, largest=True)
        self.rejected |= newly
        return spent, boundary

    @staticmethod
    def rejects(statistic: float, boundary: float) -> bool:
        """Whether the observed statistic is above the boundary (ties do not reject)."""
        return bool(_above(np.array([statistic]), boundary)[0])


@dataclass
class _Acceptance:
    """The acceptance side of :func:`sequential_looks`, look to look (whichever statistic)."""

    design: SequentialDesign
    seed: int
    history_n: list[npt.NDArray[np.int64]]
    history_c: list[npt.NDArray[np.int64]]
    calibrated: tuple[list[float], list[float]] = field(default_factory=lambda: ([], []))
    alternatives: _Alternatives | None = None

    @classmethod
    def start(
        cls,
        stage_counts: Sequence[tuple[npt.ArrayLike, npt.ArrayLike]],
        design: SequentialDesign,
        seed: int,
    ) -> _Acceptance:
        history_n = [np.asarray(c, dtype=np.int64) for c, _ in stage_counts]
        history_c = [np.asarray(f, dtype=np.int64) for _, f in stage_counts]
        state = cls(design, seed, history_n, history_c)
        if design.acceptance == "calibrated" and design.beta > 0 and history_n:
            n = history_n[0].shape[0]
            shapes = design_shapes(n, design.max_window, design.rise, design.cell_rise)
            planned = [np.full((n, n), b - a, dtype=np.int64) for a, b in design.bounds[:-1]]
            state.calibrated = calibrated_acceptance(
                history_n, history_c, shapes, design.beta, design.alternatives, seed, planned
            )
        return state

    def look(
        self,
        index: int,
        n_s: npt.NDArray[np.int64],
        counts_cum: npt.NDArray[np.int64],
        fails_cum: npt.NDArray[np.int64],
        statistic: float,
        last: bool,
    ) -> tuple[float, float]:
        """``(accept_statistic, accept_boundary)`` of look ``index + 1`` (0-based ``index``);
        the run may pass when the statistic is below the boundary."""
        design = self.design
        n_total = int(counts_cum.sum())
        if design.beta <= 0 or last or n_total == 0:
            return statistic, float("-inf")
        n = n_s.shape[0]
        if design.acceptance == "calibrated":
            values, boundaries = self.calibrated
            return values[index], boundaries[index]
        if design.acceptance == "conditional":
            shapes = design_shapes(n, design.max_window, design.rise, design.cell_rise)
            level = interval_level(design.beta, len(design.bounds))
            history = np.stack(self.history_c[: index + 1])[None]
            value = acceptance_llr(np.stack(self.history_n[: index + 1]), history, shapes, level)
            return float(value[0]), math.log(ville_beta(design.beta))
        if design.acceptance == "mixture":
            side = min(2, design.max_window, n)
            value = mixture_llr(fails_cum[None], counts_cum, design.rise, side)
            return float(value[0]), math.log(design.beta)
        return statistic, self._scan(index, n_s, counts_cum, fails_cum)

    def _scan(
        self,
        index: int,
        n_s: npt.NDArray[np.int64],
        counts_cum: npt.NDArray[np.int64],
        fails_cum: npt.NDArray[np.int64],
    ) -> float:
        """The ``scan`` acceptance's boundary (the design before the martingale ones)."""
        design, stage = self.design, index + 1
        if design.alternatives <= 0:
            return float("-inf")
        if self.alternatives is None:
            self.alternatives = _Alternatives.start(n_s.shape[0], design, self.seed)
        alternatives = self.alternatives
        pooled = int(fails_cum.sum()) / int(counts_cum.sum())
        rng = _stage_rng(self.seed, stage, ALTERNATIVE_STREAM)
        alternatives.add_stage(n_s, pooled, design.rise, rng)
        paths = batch_maxima(alternatives.failures, counts_cum, design.max_window)
        t = design.bounds[index][1] / design.k
        beta_spent = alpha_spent(t, design.beta, design.spending)
        allowed_pass = math.floor(beta_spent * (design.alternatives + 1) + 1e-9)
        allowed_pass -= 1 + alternatives.accepted
        if allowed_pass < 0:
            return float("-inf")
        boundary, passed_now = _most_extreme(
            paths, alternatives.running, allowed_pass, largest=False
        )
        alternatives.accepted += int(passed_now.sum())
        alternatives.running &= ~passed_now
        return boundary


def sequential_looks(
    stage_counts: Sequence[tuple[npt.ArrayLike, npt.ArrayLike]],
    design: SequentialDesign,
    seed: int,
) -> list[Look]:
    """The looks of the stages observed so far, up to the first that decides.

    Parameters
    ----------
    stage_counts
        ``(counts, failures)`` per stage, each ``N x N``: the rollouts of that stage only
        (error outcomes excluded).
    design
        The test's settings.
    seed
        Run seed (it seeds each stage's permutation stream).

    Returns
    -------
    list of Look
        One per stage given, stopping at the first ``"fail"`` or ``"pass"``; the last
        stage of the design never answers ``"continue"``.
    """
    bounds = design.bounds
    n_looks = len(bounds)
    if len(stage_counts) > n_looks:
        raise ValueError(f"{len(stage_counts)} stages given, the design has {n_looks}")
    R = design.permutations
    looks: list[Look] = []
    counts_cum: npt.NDArray[np.int64] | None = None
    fails_cum: npt.NDArray[np.int64] | None = None
    perm_cum: npt.NDArray[np.int64] | None = None
    rejection = PermutationSpending.start(design.alpha, design.spending, R)
    acceptance = _Acceptance.start(stage_counts, design, seed)
    for index, (counts, failures) in enumerate(stage_counts):
        stage = index + 1
        n_s = np.asarray(counts, dtype=np.int64)
        c_s = np.asarray(failures, dtype=np.int64)
        n = n_s.shape[0]
        counts_cum = n_s.copy() if counts_cum is None else counts_cum + n_s
        fails_cum = c_s.copy() if fails_cum is None else fails_cum + c_s
        drawn = permuted_cell_failures(n_s, int(c_s.sum()), R, _stage_rng(seed, stage))
        drawn = drawn.reshape(R, n, n)
        perm_cum = drawn if perm_cum is None else perm_cum + drawn
        statistic = float(window_llrs(counts_cum, fails_cum, design.max_window)[1].max())
        last = stage == n_looks
        null_maxima = partial(_common_total_maxima, perm_cum, counts_cum, design.max_window)
        spent, reject_boundary = rejection.look(bounds[index][1] / design.k, last, null_maxima)
        fail = rejection.rejects(statistic, reject_boundary)
        n_total = int(counts_cum.sum())
        accept_statistic, accept_boundary = acceptance.look(
            index, n_s, counts_cum, fails_cum, statistic, last
        )
        if fail:
            decision = "fail"
        elif last or bool(_below(np.array([accept_statistic]), accept_boundary)[0]):
            decision = "pass"
        else:
            decision = "continue"
        looks.append(
            Look(
                stage=stage,
                k_per_cell=bounds[index][1],
                n_rollouts=n_total,
                statistic=statistic,
                reject_boundary=reject_boundary,
                accept_boundary=accept_boundary,
                alpha_spent=spent,
                accept_statistic=accept_statistic,
                decision=decision,
            )
        )
        if decision != "continue":
            break
    return looks
