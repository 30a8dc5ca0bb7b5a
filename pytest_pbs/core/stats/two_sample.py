"""Two-sample tests of a rise in failure rate: paired (discordant pairs) and independent runs.

Paired runs (same positions, same rollout seeds) are tested on their discordant pairs: the
exact McNemar / sign test per cell or pooled, Fisher's exact test of the discordant pairs
inside against outside a region. Independent runs: Fisher's exact test per cell, the exact
stratified test of a rise over many cells (each cell its own stratum). Each test's name, as
printed, is a constant here. The window scan of a rise is :mod:`~pytest_pbs.core.stats.rise_scan`.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

PAIRED_CELL_TEST = "exact McNemar (sign test on discordant pairs)"
INDEPENDENT_CELL_TEST = "one-sided Fisher exact (independent samples)"
STRATIFIED_TEST = "exact stratified test (per-cell hypergeometric laws, independent samples)"
DISCORDANT_CONTRAST_TEST = "Fisher exact on the discordant pairs, inside vs outside"
PERMUTED_CONTRAST_TEST = "contrast of the rise inside vs outside (run labels permuted per cell)"
SCAN_TEST_PAIRED = "two-sample window scan (pair outcomes swapped per cell)"
SCAN_TEST_INDEPENDENT = "two-sample window scan (run labels permuted per cell)"
#: Names of release 0.1's tests, no longer used by the gate (kept for one release).
GLOBAL_INDEPENDENT_TEST = "mid-p Fisher (independent samples)"
PAIRED_CONTRAST_TEST = "exact conditional test of the paired change, inside vs outside"
INDEPENDENT_CONTRAST_TEST = "Wald z of the rise inside minus the rise outside (Agresti-Caffo)"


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

    Not used by the gate: it treats a region's pairs as a random subset of all pairs, but
    discordance is larger where the failure rate is higher, so its size exceeds its level
    (:func:`discordant_contrast_p` conditions on both discordant counts instead). Each pair's
    change is +1 (worse), -1 (better) or 0. Under the null the inside pairs are a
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

    Not used by the gate (an approximation; the gate permutes run labels within cells).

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


def discordant_contrast_p(worse_in: int, better_in: int, worse_out: int, better_out: int) -> float:
    """One-sided Fisher exact p-value that a discordant pair is more often *worse* inside.

    Conditional on both discordant counts ``d_in = worse_in + better_in`` and ``d_out``, and on
    all worse pairs, ``worse_in`` is hypergeometric when a discordant pair is equally likely
    to be worse inside and outside: the table ``[[worse_in, better_in], [worse_out,
    better_out]]`` of Fisher's test. 1 when either side has no discordant pair.
    """
    d_in, d_out = worse_in + better_in, worse_out + better_out
    if d_in == 0 or d_out == 0:
        return 1.0
    from scipy.stats import hypergeom

    total_worse = worse_in + worse_out
    return float(min(1.0, hypergeom.sf(worse_in - 1, d_in + d_out, total_worse, d_in)))


def _stratified_law(
    n_before: np.ndarray,
    failures_before: np.ndarray,
    n_after: np.ndarray,
    failures_after: np.ndarray,
) -> tuple[np.ndarray, int]:
    """The law of the current run's failures summed over the strata (cells both runs have) as
    ``(pmf, smallest value)``."""
    from scipy.stats import hypergeom

    law = np.ones(1)
    offset = 0
    for nb, cb, na, ca in zip(n_before, failures_before, n_after, failures_after, strict=True):
        total, failed = int(nb + na), int(cb + ca)
        low, high = max(0, failed - int(nb)), min(failed, int(na))
        offset += low
        if high > low:
            support = np.arange(low, high + 1)
            law = np.convolve(law, hypergeom.pmf(support, total, failed, int(na)))
    return law, offset


def stratified_rise_p(
    n_before: npt.ArrayLike,
    failures_before: npt.ArrayLike,
    n_after: npt.ArrayLike,
    failures_after: npt.ArrayLike,
    *,
    fall: bool = False,
) -> float:
    """Exact one-sided p-value that the failure rate rose (``fall``: fell), cell by cell.

    Each cell is a stratum: given its failures of both runs, the current run's failures are
    hypergeometric when both runs share the cell's failure rate (whatever it is), independently
    across cells, so their sum has the convolution of those laws (the exact conditional test
    of a common odds ratio of 1, Mantel-Haenszel's setting). The p-value is ``P(T >= t)``
    (``fall``: ``P(T <= t)``). Cells that either run lacks carry no evidence; 1 when none
    carries any.
    """
    arrays = [
        np.asarray(a, dtype=np.int64).ravel()
        for a in (n_before, failures_before, n_after, failures_after)
    ]
    keep = (arrays[0] > 0) & (arrays[2] > 0)
    nb, cb, na, ca = (a[keep] for a in arrays)
    law, offset = _stratified_law(nb, cb, na, ca)
    if law.size == 1:
        return 1.0
    index = int(ca.sum()) - offset
    tail = law[: index + 1].sum() if fall else law[index:].sum()
    return float(min(1.0, max(0.0, tail)))
