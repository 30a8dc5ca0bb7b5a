"""Honest power: the smallest blind spot a run's budget could have detected.

For a planted blind spot of ``m`` cells at failure rate ``p + delta`` on a background at the
run's FR ``p``, with the run's rollouts per cell, the scan detects it when the LLR of its own
window exceeds the critical LLR of the run's scan (the threshold its acceptance rule implies).
The detection probability of that event is computed exactly from the two binomial
distributions (``C_in ~ Bin(n_in, p + delta)``, ``C_out ~ Bin(n_out, p)``, the rare tails cut
off at ``1e-12`` and, for very large budgets, neighbouring outside counts pooled), and the
smallest ``delta`` with probability ``>= power`` is found by 12 bisection steps (to 1/4096 of
``1 - p``). Only windows the scan scores count: a 2x2 blind spot is its own window when the
largest window side ``W >= 2``; with ``W = 1`` the scan sees it only through its four cells, and
the detection event is "one of the four cells' own LLR exceeds the critical LLR"
(:func:`cells_detection_probability`, exact given the binomials). Other windows can only add
detections, so the figure is an upper bound of the true smallest detectable rise (a
conservative claim of power).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pytest_pbs.core.stats.llr import scan_llr

#: The rise a run must be able to see in a 2x2 blind spot not to be called underpowered.
REFERENCE_RISE = 0.25
#: Target detection probability of the smallest detectable rise.
TARGET_POWER = 0.8
#: A run whose FR is within this of 0 or 1 cannot show a positional blind spot.
ALMOST_EVERYWHERE = 0.02
#: Most support points kept per binomial (neighbouring outside counts are pooled beyond it).
_MAX_SUPPORT = 400


def binomial_pmf(values: npt.NDArray[np.int64], n: int, q: float) -> npt.NDArray[np.float64]:
    """``P(Bin(n, q) = v)`` for each ``v`` of ``values``, from log-gamma (the pmf of
    ``scipy.stats.binom`` to about 1e-13 relative; it saves every run's analysis the 0.4-0.6 s
    import of ``scipy.stats``)."""
    from scipy.special import gammaln, xlog1py, xlogy  # scipy on use, not at plugin load

    k = np.asarray(values, dtype=np.float64)
    log_pmf = gammaln(n + 1.0) - gammaln(k + 1.0) - gammaln(n - k + 1.0)
    log_pmf += xlogy(k, q) + xlog1py(n - k, -q)
    return np.asarray(np.exp(log_pmf), dtype=np.float64)


def _support(n: int, q: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Values and probabilities of ``Bin(n, q)`` within 8 standard deviations (+8) of the
    mean, without the points below ``1e-12`` of the mode."""
    spread = 8.0 * math.sqrt(n * q * (1 - q)) + 8.0
    values = np.arange(max(math.floor(n * q - spread), 0), min(math.ceil(n * q + spread), n) + 1)
    probs = binomial_pmf(values, n, q)
    keep = probs >= 1e-12 * probs.max()
    values, probs = values[keep], probs[keep]
    if values.size > _MAX_SUPPORT:
        edges = np.linspace(0, values.size, _MAX_SUPPORT + 1).astype(int)
        pooled_p = np.add.reduceat(probs, edges[:-1])
        pooled_v = np.add.reduceat(probs * values, edges[:-1]) / np.maximum(pooled_p, 1e-300)
        return np.round(pooled_v), pooled_p
    return values.astype(np.float64), probs


def detection_probability(
    delta: float,
    p: float,
    n_in: int,
    n_out: int,
    critical: float,
    outside: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]] | None = None,
) -> float:
    """Probability that a window of ``n_in`` rollouts at ``p + delta`` has LLR ``> critical``
    against ``n_out`` rollouts at ``p`` (``outside``: the support of ``Bin(n_out, p)``, if
    already computed)."""
    v_in, p_in = _support(n_in, min(1.0, p + delta))
    v_out, p_out = outside if outside is not None else _support(n_out, p)
    llr = scan_llr(v_in[:, None], n_in, v_in[:, None] + v_out[None, :], n_in + n_out)
    return float((p_in[:, None] * p_out[None, :] * (llr > critical)).sum())


def _none_above(k: int, cells: int) -> npt.NDArray[np.float64]:
    """``(k + 1, cells k + 1)``: row ``t``, column ``T``: the share of the ways to spread ``T``
    failures over ``cells`` cells of ``k`` rollouts each with every cell at most ``t``."""
    from scipy.special import comb  # scipy on use, not at plugin load

    weights = comb(k, np.arange(k + 1))
    table = np.zeros((k + 1, cells * k + 1))
    for t in range(k + 1):
        poly = np.where(np.arange(k + 1) <= t, weights, 0.0)
        total = np.ones(1)
        for _ in range(cells):
            total = np.convolve(total, poly)
        table[t] = total
    return table / comb(cells * k, np.arange(cells * k + 1))


def cells_detection_probability(
    delta: float,
    p: float,
    k: int,
    cells: int,
    n_out: int,
    critical: float,
    outside: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]] | None = None,
) -> float:
    """Probability that one of ``cells`` cells of ``k`` rollouts at ``p + delta`` has its own
    LLR ``> critical``, the other ``n_out`` rollouts at ``p``.

    Given the outside failures ``C_out`` and the spot's total ``T``, the cells' failures are
    hypergeometric over the equal cells, and a cell's LLR (its totals fixed) grows with its
    failures, so none fires exactly when every cell holds at most ``t*(C_out + T)`` failures
    (:func:`_none_above`); summed over the laws of ``C_out`` and ``T ~ Bin(cells k, p + delta)``.
    """
    if cells == 1:
        return detection_probability(delta, p, k, n_out, critical, outside)
    v_out, p_out = outside if outside is not None else _support(n_out, p)
    n_spot = cells * k
    v_in = np.arange(n_spot + 1, dtype=np.float64)
    p_in = binomial_pmf(v_in.astype(np.int64), n_spot, min(1.0, p + delta))
    total = v_in[:, None] + v_out[None, :]  # (T, C_out)
    c = np.arange(k + 1, dtype=np.float64)
    llr = scan_llr(c[None, None, :], k, total[..., None], n_spot + n_out)
    fires = (llr > critical) & (c[None, None, :] <= total[..., None])
    threshold = np.where(fires.any(axis=2), fires.argmax(axis=2) - 1, k)  # largest quiet count
    none = _none_above(k, cells)[np.clip(threshold, 0, k), v_in.astype(np.int64)[:, None]]
    none = np.where(threshold < 0, 0.0, none)
    return float(1.0 - (p_in[:, None] * p_out[None, :] * none).sum())


def detectable_rise(
    p: float,
    n_in: int,
    n_out: int,
    critical: float,
    power: float = TARGET_POWER,
    cells: int = 1,
) -> float | None:
    """Smallest ``delta`` detected with probability ``>= power``; ``None`` if no
    ``delta <= 1 - p`` is (or the critical LLR is infinite).

    ``cells = 1``: one scored window of ``n_in`` rollouts; ``cells > 1``: the spot is seen only
    through ``cells`` single cells of ``n_in`` rollouts each (:func:`cells_detection_probability`).
    """
    if not math.isfinite(critical) or n_in <= 0 or n_out <= 0 or not 0 <= p < 1:
        return None
    top = 1.0 - p
    outside = _support(n_out, p)

    def detected(delta: float) -> bool:
        chance = cells_detection_probability(delta, p, n_in, cells, n_out, critical, outside)
        return chance >= power

    if not detected(top):
        return None
    lo, hi = 0.0, top
    for _ in range(12):
        mid = (lo + hi) / 2
        if detected(mid):
            hi = mid
        else:
            lo = mid
    return hi


@dataclass(frozen=True)
class PowerFigures:
    """What a run's budget could detect, and whether its PASS means anything.

    Attributes
    ----------
    fr : float
        Background failure rate used (the run's FR).
    rollouts_per_cell : float
        Mean rollouts per cell with rollouts.
    critical_llr : float
        The scan's acceptance threshold the figures refer to.
    power : float
        Detection probability the figures are for (0.8).
    rise_1cell, rise_2x2 : float or None
        Smallest rise above ``fr`` of a 1-cell and a 2x2-cell blind spot detected with
        probability ``power`` by the windows the scan scores (``max_window``); ``None`` when
        even a blind spot failing every rollout is not.
    status : str
        ``"ok"``, ``"underpowered"`` (a +0.25 2x2 blind spot could not have been seen with
        80% power) or ``"inconclusive"`` (the policy fails or succeeds almost everywhere).
    reason : str or None
        Why the status is not ``"ok"``.
    """

    fr: float
    rollouts_per_cell: float
    critical_llr: float
    power: float
    rise_1cell: float | None
    rise_2x2: float | None
    status: str
    reason: str | None
    max_window: int = 3


def power_figures(
    counts: npt.ArrayLike, failures: npt.ArrayLike, critical: float, max_window: int = 3
) -> PowerFigures | None:
    """:class:`PowerFigures` of a run from its per-cell counts; ``None`` without rollouts.

    ``max_window`` is the scan's largest window side: with 1 a 2x2 blind spot is seen only
    through its single cells."""
    n_grid = np.asarray(counts, dtype=np.int64)
    n_total = int(n_grid.sum())
    c_total = int(np.asarray(failures, dtype=np.int64).sum())
    used = int((n_grid > 0).sum())
    if n_total == 0 or used == 0:
        return None
    fr = c_total / n_total
    per_cell = n_total / used
    rises: list[float | None] = []
    for cells in (1, 4):
        n_in = min(round(cells * per_cell), n_total - 1)
        if cells > 1 and max_window < 2:
            k_cell = max(1, min(round(per_cell), (n_total - 1) // cells))
            rises.append(
                detectable_rise(fr, k_cell, n_total - cells * k_cell, critical, cells=cells)
            )
        else:
            rises.append(detectable_rise(fr, n_in, n_total - n_in, critical))
    status, reason = "ok", None
    if fr >= 1 - ALMOST_EVERYWHERE or fr <= ALMOST_EVERYWHERE:
        status = "inconclusive"
        word = "failed" if fr >= 0.5 else "succeeded"
        share = fr if fr >= 0.5 else 1 - fr
        reason = (
            f"the policy {word} in {100 * share:.1f}% of its {n_total} rollouts: a positional "
            "blind spot needs a failure rate that varies over the table"
        )
    elif not math.isfinite(critical):
        status = "underpowered"
        reason = "no permutation scan ran, so no blind spot could be detected"
    elif rises[1] is None or rises[1] > REFERENCE_RISE:
        status = "underpowered"
        if rises[1] is None:
            needs = f"no 2x2 blind spot above FR {fr:.2f}, however strong, is seen"
        else:
            needs = f"a 2x2 blind spot needs +{rises[1]:.2f} above FR {fr:.2f} to be seen"
        if max_window < 2:
            needs += " through its single cells (max window 1)"
        reason = (
            f"{needs} with 80% power at {per_cell:.0f} rollouts per cell; "
            f"a +{REFERENCE_RISE:.2f} one could have been missed"
        )
    return PowerFigures(
        fr=fr,
        rollouts_per_cell=per_cell,
        critical_llr=critical,
        power=TARGET_POWER,
        rise_1cell=rises[0],
        rise_2x2=rises[1],
        status=status,
        reason=reason,
        max_window=max_window,
    )
