"""Early acceptance (PASS) calibrated on the blind-spot alternative itself, given the totals.

The family is :mod:`~pytest_pbs.core.stats.acceptance`'s: for a square side ``s`` (``1 .. W``,
below the grid's side), one ``s x s`` window ``w`` drawn uniformly, every cell outside it
failing with one probability ``p`` (any value) and every cell of ``w`` with a probability
``q >= min(1, p + delta_s)``, rollouts independent. Given stage ``i``'s failure total ``T_i``,
the data of the stage follow ``P_0(x | T_i) exp(lambda X_i - A_i(lambda))`` with ``X_i`` the
window's failures, ``P_0`` the flat (central hypergeometric) law and
``lambda = logit q - logit p``, which is at least ``lambda_s = 2 logit((1 + delta_s) / 2)``
for every ``p`` (:func:`~pytest_pbs.core.stats.acceptance.logit_rise`).

Per shape the look computes, for the observed history and for ``M`` histories simulated from
that law at ``lambda_s`` given the observed totals (each with its own uniformly drawn window,
stage ``i`` from its own seeded stream, so a simulated history's stages are the same from
whichever look), the statistic

``V_j = log mean_w exp(lambda_s S_w - A_w(lambda_s))`` (``S_w`` the window's failures over stages
``1..j``, ``A_w = sum_i A_i``), set to ``+inf`` when any window holds more failures than its
mean under ``lambda_s``, ``S_w > A_w'(lambda_s)``.

The shape's test passes at look ``j`` when the observed ``V_j`` is below the ``(a_j + 1)``-th
smallest ``V_j`` of the simulated histories still running, ``a_j = floor(b_j (M + 1)) - 1 -``
(simulated histories stopped before); those ``a_j + 1`` stop whether or not the observed one
passed. ``b_j`` is a beta-spending schedule (:func:`schedule`). The run passes at the first look
whose observed ``V_j`` is below every shape's boundary.

Why it holds: given the totals the observed history at ``lambda_s`` and the simulated ones are
exchangeable, and the rule is the symmetric one seen from the observed history, so it passes a
shape's test by look ``j`` with probability at most ``floor(b_j (M + 1)) / (M + 1) <= beta``.
For a larger ``lambda`` (any other ``p``, any larger ``q``) the law of stages ``1..j`` is the one
at ``lambda_s`` times ``exp((lambda - lambda_s) S_w - (A_w(lambda) - A_w(lambda_s)))`` for the
spot's window ``w``, a concave function of ``lambda`` that is 0 at ``lambda_s`` with slope
``S_w - A_w'(lambda_s) <= 0`` wherever the test passes, so never above 1 there: the pass
probability at ``lambda`` is at most the one at ``lambda_s``. A spot of the family is thus passed
early with probability at most ``beta``, for every background rate, rise and stopping look.
Exact when the windows of a shape hold equal numbers of rollouts in each stage (what every run
without error outcomes has); the bound is an average over the spot's position.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.special import logsumexp

from pytest_pbs.core.stats.acceptance import _log_hypergeometric, logit_rise
from pytest_pbs.core.stats.selection import block_sums, summed_area

#: Second entropy word of the simulated alternative histories (third: shape side, fourth: stage).
CALIBRATED_STREAM = 0xE7
#: Simulated histories of the design schedule (``spending``), and its entropy word.
DESIGN_PATHS = 2000
DESIGN_STREAM = 0xE8
#: The constant boundary of the schedule's histories crosses this share of them.
DESIGN_BETA = 0.04
#: Largest log odds ratio simulated (a spot capped at rate 1 rises without bound; any value
#: below the true rise keeps the bound).
LAM_CAP = 10.0
#: How the shapes' statistics are combined (``mix``: ``log mean_s exp(V_s)``; ``max``).
COMBINE = "mix"
_TIE = 1e-9

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class StageLaw:
    """One stage's law of one shape's windows given the stage total.

    Attributes
    ----------
    n_in : numpy.ndarray
        ``(V,)`` rollouts of each window in the stage.
    log_a, mean : numpy.ndarray
        ``(V,)`` ``A_i(lambda)`` and ``A_i'(lambda)`` (the window's mean failures) per window.
    cdf : numpy.ndarray
        ``(V, X)`` cumulative distribution of the window's failures at ``lambda``.
    """

    n_in: npt.NDArray[np.int64]
    log_a: Array
    mean: Array
    cdf: Array


def stage_law(counts: npt.ArrayLike, total: int, side: int, lam: float) -> StageLaw:
    """The law at odds ratio ``exp(lam)`` of every ``side x side`` window's failures given the
    stage's failure ``total`` (Fisher's noncentral hypergeometric)."""
    grid = np.asarray(counts, dtype=np.int64)
    n_in = block_sums(summed_area(grid), side, side).reshape(-1)
    sizes, index = np.unique(n_in, return_inverse=True)
    n_total = float(grid.sum())
    inside = sizes.astype(np.float64)
    x, log_p0 = _log_hypergeometric(inside, n_total - inside, np.full(inside.shape, float(total)))
    tilted = log_p0 + lam * x[None, :]
    log_a = logsumexp(tilted, axis=1)
    pmf = np.exp(tilted - log_a[:, None])
    cdf = np.cumsum(pmf, axis=1)
    cdf[:, -1] = 1.0
    index = np.asarray(index).reshape(-1)
    return StageLaw(n_in, log_a[index], (pmf * x).sum(axis=1)[index], cdf[index])


def draw_stage(
    counts: npt.ArrayLike,
    total: int,
    windows: npt.NDArray[np.int64],
    law: StageLaw,
    members: npt.NDArray[np.bool_],
    rng: np.random.Generator,
) -> npt.NDArray[np.int64]:
    """``(M, n, n)`` failures of one stage, one history per entry of ``windows``.

    The window's failures are drawn from ``law``; they fall uniformly on the window's
    rollouts, the rest of the ``total`` uniformly on the other rollouts (the conditional law of
    the family given the total). ``members[v]`` flags the cells of window ``v``.
    """
    grid = np.asarray(counts, dtype=np.int64)
    n = grid.shape[0]
    cell_of = np.repeat(np.arange(n * n), grid.reshape(-1))  # one entry per rollout
    m = windows.size
    inside = law.n_in[windows]
    hits = (rng.random(m)[:, None] > law.cdf[windows]).sum(axis=1)
    keys = rng.random((m, cell_of.size)) + ~members[windows][:, cell_of]
    order = np.argsort(keys, axis=1)
    place = np.arange(cell_of.size)[None, :]
    failed = (place < hits[:, None]) | (
        (place >= inside[:, None]) & (place < (inside + total - hits)[:, None])
    )
    flat = (np.arange(m)[:, None] * (n * n) + cell_of[order])[failed]
    out = np.bincount(flat, minlength=m * n * n).reshape(m, n, n)
    return out.astype(np.int64)


def window_members(n: int, side: int) -> npt.NDArray[np.bool_]:
    """``(V, n * n)``: the cells of each ``side x side`` window, windows in block-sum order."""
    starts = [(r, c) for r in range(n - side + 1) for c in range(n - side + 1)]
    members = np.zeros((len(starts), n, n), dtype=bool)
    for v, (r, c) in enumerate(starts):
        members[v, r : r + side, c : c + side] = True
    return members.reshape(len(starts), n * n)


def shape_values(
    failures: npt.NDArray[np.int64], side: int, lam: float, log_a: Array, mean: Array
) -> Array:
    """``V`` of each cumulative failure map ``(M, n, n)``: ``log mean_w exp(lam S_w - A_w)``,
    ``+inf`` where some window's ``S_w`` exceeds its mean ``A_w'`` under ``lam``."""
    sums = block_sums(summed_area(failures), side, side).reshape(failures.shape[0], -1)
    terms = lam * sums - log_a[None, :]
    top = terms.max(axis=1, keepdims=True)
    value = top[:, 0] + np.log(np.exp(terms - top).mean(axis=1))
    above = (sums > mean[None, :] + 1e-9).any(axis=1)
    return np.asarray(np.where(above, np.inf, value), dtype=np.float64)


def _stream(seed: int, side: int, stage: int) -> np.random.Generator:
    words = [seed, CALIBRATED_STREAM, side, stage]
    return np.random.default_rng(np.random.SeedSequence(words))


def is_below(value: float, boundary: float) -> bool:
    """``value < boundary``, ties within a relative ``1e-9`` not below."""
    if not math.isfinite(value):
        return False
    if not math.isfinite(boundary):
        return boundary > 0
    return value < boundary - _TIE * max(1.0, abs(boundary))


@dataclass
class Family:
    """The shapes of the family and, per shape, ``A_w`` and ``A_w'`` at its least rise over the
    stages so far (shared by the observed and every simulated history)."""

    sides: list[int]
    rises: list[float]
    members: list[npt.NDArray[np.bool_]]
    log_a: list[Array]
    mean: list[Array]
    laws: list[StageLaw] = field(default_factory=list)

    @classmethod
    def start(cls, n: int, shapes: Sequence[tuple[int, float]]) -> Family:
        members = [window_members(n, side) for side, _ in shapes]
        return cls(
            sides=[side for side, _ in shapes],
            rises=[min(logit_rise(delta), LAM_CAP) for _, delta in shapes],
            members=members,
            log_a=[np.zeros(m.shape[0]) for m in members],
            mean=[np.zeros(m.shape[0]) for m in members],
        )

    def add_stage(self, counts: npt.NDArray[np.int64], total: int) -> None:
        """Stage ``i``'s law of every shape given its total."""
        self.laws = [
            stage_law(counts, total, side, lam)
            for side, lam in zip(self.sides, self.rises, strict=True)
        ]
        self.log_a = [a + law.log_a for a, law in zip(self.log_a, self.laws, strict=True)]
        self.mean = [a + law.mean for a, law in zip(self.mean, self.laws, strict=True)]

    def values(self, failures: npt.NDArray[np.int64]) -> Array:
        """``V`` of cumulative failure maps ``(M, n, n)``: ``log mean_s exp(V_s)`` over the
        shapes, ``+inf`` where some shape's window holds more than its mean."""
        each = np.stack(
            [
                shape_values(failures, side, lam, log_a, mean)
                for side, lam, log_a, mean in zip(
                    self.sides, self.rises, self.log_a, self.mean, strict=True
                )
            ]
        )
        if COMBINE == "max":
            return np.asarray(each.max(axis=0), dtype=np.float64)
        top = each.max(axis=0)
        with np.errstate(invalid="ignore"):
            mixed = top + np.log(np.exp(each - top).mean(axis=0))
        return np.asarray(np.where(np.isfinite(top), mixed, np.inf), dtype=np.float64)


@dataclass
class _Alternative:
    """One shape's simulated histories at its least rise, look to look."""

    shape: int
    windows: npt.NDArray[np.int64]
    failures: npt.NDArray[np.int64]
    running: npt.NDArray[np.bool_]
    stopped: int = 0

    @classmethod
    def start(cls, family: Family, shape: int, n: int, paths: int, seed: int) -> _Alternative:
        side = family.sides[shape]
        windows = _stream(seed, side, 0).integers(0, family.members[shape].shape[0], paths)
        return cls(
            shape=shape,
            windows=windows,
            failures=np.zeros((paths, n, n), dtype=np.int64),
            running=np.ones(paths, dtype=bool),
        )

    def add_stage(
        self, family: Family, counts: npt.NDArray[np.int64], total: int, stage: int, seed: int
    ) -> None:
        """Every history's stage ``stage`` given its total."""
        side = family.sides[self.shape]
        law, members = family.laws[self.shape], family.members[self.shape]
        rng = _stream(seed, side, stage)
        self.failures += draw_stage(counts, total, self.windows, law, members, rng)

    def boundary(self, family: Family, spent: float) -> float:
        """This look's boundary: the ``(a_j + 1)``-th smallest running ``V``; those histories
        stop (``+inf`` once no running history is left beyond the slots; ``-inf``: no slot)."""
        paths = self.windows.size
        allowed = math.floor(spent * (paths + 1) + 1e-9) - 1 - self.stopped
        if allowed < 0:
            return -math.inf
        index = np.flatnonzero(self.running)
        values = family.values(self.failures[index])
        if allowed >= index.size:
            chosen, cut = index, math.inf
        else:
            order = np.argsort(values, kind="stable")
            chosen, cut = index[order[: allowed + 1]], float(values[order[allowed]])
        self.running[chosen] = False
        self.stopped += chosen.size
        return cut


def calibrated_acceptance(
    stage_counts: Sequence[npt.ArrayLike],
    stage_failures: Sequence[npt.ArrayLike],
    shapes: Sequence[tuple[int, float]],
    beta: float,
    paths: int,
    seed: int,
    planned: Sequence[npt.ArrayLike],
) -> tuple[list[float], list[float]]:
    """The calibrated acceptance statistic and boundary of the looks given (at most
    ``len(planned)``, the looks that may accept).

    Parameters
    ----------
    stage_counts, stage_failures
        ``(n, n)`` rollouts and failures of each stage so far.
    shapes
        ``(side, delta)`` of the family (:func:`~pytest_pbs.core.stats.acceptance.design_shapes`).
    beta
        Probability of passing a spot of the family early allowed.
    paths
        Simulated histories per shape, ``M``.
    seed
        Run seed (it seeds the simulated histories).
    planned
        ``(n, n)`` planned rollouts of each look that may accept (the spending schedule's).

    Returns
    -------
    tuple of (list of float, list of float)
        Per look, the observed ``V`` and the boundary (the smallest over the shapes); the run
        may pass at the first look whose ``V`` is below its boundary.
    """
    looks = min(len(stage_counts), len(planned))
    if looks == 0 or not shapes:
        return [], []
    counts = [np.asarray(c, dtype=np.int64) for c in stage_counts[:looks]]
    failures = [np.asarray(f, dtype=np.int64) for f in stage_failures[:looks]]
    n = counts[0].shape[0]
    rate = (float(failures[0].sum()) + 1.0) / (float(counts[0].sum()) + 2.0)
    fractions = schedule([np.asarray(c, dtype=np.int64) for c in planned], rate, shapes)
    family = Family.start(n, shapes)
    alternatives = [_Alternative.start(family, s, n, paths, seed) for s in range(len(shapes))]
    observed: npt.NDArray[np.int64] = np.zeros((n, n), dtype=np.int64)
    values, boundaries = [], []
    for j in range(looks):
        total = int(failures[j].sum())
        family.add_stage(counts[j], total)
        observed = observed + failures[j]
        cuts = []
        for alternative in alternatives:
            alternative.add_stage(family, counts[j], total, j + 1, seed)
            cuts.append(alternative.boundary(family, beta * float(fractions[j])))
        values.append(float(family.values(observed[None])[0]))
        boundaries.append(min(cuts))
    return values, boundaries


def schedule(
    planned: Sequence[npt.NDArray[np.int64]], rate: float, shapes: Sequence[tuple[int, float]]
) -> Array:
    """Cumulative share of beta each look that may accept spends: a constant boundary's.

    For each shape :data:`DESIGN_PATHS` histories are simulated from its law at its least rise
    on the ``planned`` stage counts, every stage's total at ``rate`` times its rollouts; ``c_s``
    is the :data:`DESIGN_BETA`-quantile of their smallest ``V`` over the looks. The shape with
    the lowest ``c_s`` sets the schedule: look ``j`` spends the share of its histories below
    ``c_s`` by then. It depends on the first stage's rate only, so it is fixed before any look it
    governs (all the bound needs); it spends where the alternative's histories would cross a
    constant boundary, not before.
    """
    key = tuple(tuple(int(v) for v in np.asarray(c).reshape(-1)) for c in planned)
    n = np.asarray(planned[0]).shape[0]
    return _schedule(key, n, round(rate, 6), tuple(shapes)).copy()


@functools.lru_cache(maxsize=256)
def _schedule(
    planned: tuple[tuple[int, ...], ...], n: int, rate: float, shapes: tuple[tuple[int, float]]
) -> Array:
    grids = [np.asarray(flat, dtype=np.int64).reshape(n, n) for flat in planned]
    family = Family.start(n, shapes)
    seed = (DESIGN_STREAM << 48) | (round(rate * 1e6) << 16) | (len(grids) << 8) | n
    alternatives = [
        _Alternative.start(family, s, n, DESIGN_PATHS, seed) for s in range(len(shapes))
    ]
    values: list[list[Array]] = [[] for _ in shapes]
    for stage, counts in enumerate(grids, 1):
        total = round(rate * float(counts.sum()))
        family.add_stage(counts, total)
        for alternative, out in zip(alternatives, values, strict=True):
            alternative.add_stage(family, counts, total, stage, seed)
            out.append(family.values(alternative.failures))
    best: tuple[float, Array] | None = None
    for out in values:
        lowest = np.minimum.accumulate(np.stack(out, axis=1), axis=1)
        cut = float(np.sort(lowest[:, -1])[max(math.ceil(DESIGN_BETA * DESIGN_PATHS) - 1, 0)])
        if math.isfinite(cut) and (best is None or cut < best[0]):
            crossed = (lowest <= cut).sum(axis=0).astype(np.float64)
            best = (cut, crossed / crossed[-1])
    if best is None:
        return np.asarray(np.arange(1, len(grids) + 1) / len(grids), dtype=np.float64)
    return np.asarray(best[1], dtype=np.float64)
