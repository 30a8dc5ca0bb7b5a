"""Early decision against a baseline (``--pbs-early-stop`` with ``--pbs-baseline``): the paired
two-sample scan as a group-sequential test.

The candidate runs in stages (stage ``j`` gives every cell its rollouts ``k_{j-1} <= k <
k_j``, :func:`~pytest_pbs.core.stats.sequential.stage_bounds`) with the baseline's run seed,
so each rollout has a partner in the baseline (same cell, same rollout seed). After stage ``j``
the discordant pairs of stages ``1..j`` give the statistic

    T_j = max( max over windows A of z(A),  z_global )

``z(A)`` the contrast of the window's worse-minus-better pairs against the other cells'
(:func:`~pytest_pbs.core.stats.rise_scan.contrast_z`, the fixed-sample gate's scan) and
``z_global = (W - D/2) / sqrt(D/4)`` over every discordant pair (a rise everywhere).

- **Reject (FAIL) when ``T_j > a_j``.** Under the same policy a pair's two outcomes are
  exchangeable, so swapping them (each discordant pair worse or better with probability 1/2)
  leaves the law unchanged: ``R`` null paths draw each stage's worse pairs per cell as
  ``Bin(d, 1/2)`` from a stream of that stage, so a path is the same at every look. The
  boundary spends ``alpha(t_j)`` (Pocock-type, :func:`~pytest_pbs.core.stats.sequential.
  alpha_spent`) by the rule of the single-run early stop: of the ``R + 1`` paths at most
  ``floor(alpha(t_j) (R + 1))`` are rejected by look ``j``, the observed path's slot spent
  whether it crossed or not; by exchangeability the observed path is rejected by look ``j``
  with probability at most ``alpha(t_j)``, whichever look stops the run.
- **Accept (PASS) when ``L_j < ln beta``** at a look before the last: ``L_j`` is the log
  mixture likelihood ratio of a design regression, "in some 2x2 window the candidate fails
  ``rise`` more often on the pairs whose baseline rollout succeeded", against "it fails at
  the pooled rate ``pi_0`` there as everywhere" (:func:`acceptance_llr`). Under the design
  regression ``exp(-L_j)`` is a nonnegative martingale with mean 1 (for a known ``pi_0``),
  so by Ville's inequality such a regression passes early with probability at most ``beta``.

At the last look ``a_S`` decides alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.stats.rise_scan import window_contrasts
from pytest_pbs.core.stats.selection import block_sums, summed_area
from pytest_pbs.core.stats.sequential import Look, PermutationSpending, stage_bounds

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

#: Second entropy word of the null paths (a stage's stream is ``[seed, stream, stage]``).
BASELINE_STREAM = 0xB5E


@dataclass(frozen=True)
class StagePairs:
    """One stage's rollouts against their baseline partners, per cell (``N x N`` each).

    Attributes
    ----------
    worse, better : numpy.ndarray
        Pairs failing only in the candidate, only in the baseline.
    baseline_successes : numpy.ndarray
        Pairs whose baseline rollout succeeded.
    rollouts : int
        Candidate rollouts of the stage (with an outcome).
    """

    worse: IntArray
    better: IntArray
    baseline_successes: IntArray
    rollouts: int


@dataclass(frozen=True)
class BaselineDesign:
    """The settings of the early decision against a baseline.

    Attributes
    ----------
    stages, k : int
        Looks and rollouts per cell of the full run.
    alpha : float
        False-alarm level over all looks.
    permutations : int
        Null paths ``R``.
    max_window : int
        Largest window side ``W``.
    rise, beta : float
        The design regression (acceptance) and the chance it may pass early.
    """

    stages: int
    k: int
    alpha: float = 0.05
    permutations: int = 999
    max_window: int = 3
    rise: float = 0.3
    beta: float = 0.04

    @property
    def bounds(self) -> list[tuple[int, int]]:
        """Rollout indices of each stage."""
        return stage_bounds(self.k, self.stages)


def _statistic(worse: FloatArray, pairs: FloatArray, max_window: int) -> FloatArray:
    """``T`` of worse-pair maps ``(..., N, N)`` over discordant pairs ``pairs`` (``N x N``)."""
    u = worse - pairs / 2.0
    v = pairs / 4.0
    gone = np.zeros(pairs.shape, dtype=bool)
    windows = window_contrasts(u, v, gone, max_window)[1]
    scan = windows.max(axis=-1) if windows.size else np.zeros(u.shape[:-2])
    total_v = float(v.sum())
    overall = u.sum(axis=(-2, -1)) / math.sqrt(total_v) if total_v > 0 else np.zeros(u.shape[:-2])
    return np.asarray(np.maximum(np.where(np.isfinite(scan), scan, 0.0), overall))


def acceptance_llr(worse: IntArray, successes: IntArray, rise: float, side: int = 2) -> float:
    """Log mixture likelihood ratio of the design regression against none (module docstring).

    On the pairs whose baseline rollout succeeded (``successes`` per cell), the candidate's
    failures (``worse``) at ``pi_0`` everywhere, against ``pi_0 + rise`` in one ``side x side``
    window drawn uniformly; ``pi_0`` the pooled share with half a failure added.
    """
    total = float(successes.sum())
    if total <= 0:
        return 0.0
    pi0 = (float(worse.sum()) + 0.5) / (total + 1.0)
    pi1 = min(pi0 + rise, 1.0 - 1e-9)
    n = worse.shape[0]
    side = min(side, n)
    per_cell = worse * math.log(pi1 / pi0) + (successes - worse) * math.log((1 - pi1) / (1 - pi0))
    blocks = block_sums(summed_area(per_cell, np.float64), side, side)
    top = float(blocks.max())
    return top + math.log(float(np.exp(blocks - top).mean()))


def _stage_rng(seed: int, stage: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, BASELINE_STREAM, stage]))


def baseline_looks(stages: Sequence[StagePairs], design: BaselineDesign, seed: int) -> list[Look]:
    """The looks of the stages observed so far, up to the first that decides.

    Returns
    -------
    list of Look
        As the single-run early stop's (``statistic`` is ``T_j``, ``accept_statistic``
        ``L_j``); the last stage of the design never answers ``"continue"``.
    """
    bounds = design.bounds
    if len(stages) > len(bounds):
        raise ValueError(f"{len(stages)} stages given, the design has {len(bounds)}")
    r = design.permutations
    looks: list[Look] = []
    rejection = PermutationSpending.start(design.alpha, "pocock", r)
    cum: dict[str, np.ndarray] = {}
    null = None
    n_rollouts = 0
    for index, pairs in enumerate(stages):
        stage = index + 1
        d = pairs.worse + pairs.better
        drawn = _stage_rng(seed, stage).binomial(d, 0.5, size=(r, *d.shape)).astype(np.float64)
        null = drawn if null is None else null + drawn
        for name in ("worse", "better", "baseline_successes"):
            value = np.asarray(getattr(pairs, name), dtype=np.int64)
            cum[name] = value if name not in cum else cum[name] + value
        n_rollouts += pairs.rollouts
        discordant = (cum["worse"] + cum["better"]).astype(np.float64)
        statistic = float(
            _statistic(cum["worse"].astype(np.float64), discordant, design.max_window)
        )
        last = stage == len(bounds)
        null_paths = partial(_statistic, null, discordant, design.max_window)
        spent, reject_boundary = rejection.look(bounds[index][1] / design.k, last, null_paths)
        fail = rejection.rejects(statistic, reject_boundary)
        accept = acceptance_llr(cum["worse"], cum["baseline_successes"], design.rise)
        accept_boundary = math.log(design.beta) if design.beta > 0 and not last else float("-inf")
        decision = "fail" if fail else ("pass" if last or accept < accept_boundary else "continue")
        looks.append(
            Look(
                stage=stage,
                k_per_cell=bounds[index][1],
                n_rollouts=n_rollouts,
                statistic=statistic,
                reject_boundary=reject_boundary,
                accept_boundary=accept_boundary,
                alpha_spent=spent,
                decision=decision,
                accept_statistic=accept,
            )
        )
        if decision != "continue":
            break
    return looks


def strongest_window(worse: IntArray, better: IntArray, max_window: int) -> list[tuple[int, int]]:
    """The cells of the window of largest contrast ``z`` (empty without discordant pairs)."""
    pairs = (worse + better).astype(np.float64)
    if pairs.sum() <= 0:
        return []
    shapes, z = window_contrasts(
        worse - pairs / 2.0, pairs / 4.0, np.zeros(pairs.shape, dtype=bool), max_window
    )
    if not np.isfinite(z.max()):
        return []
    r, c, h, w = (int(v) for v in shapes[int(np.argmax(z))])
    return [(r + i, c + j) for i in range(h) for j in range(w)]
