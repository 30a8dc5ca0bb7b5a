"""Wilson score intervals for cell failure rates."""

from __future__ import annotations

import math


def wilson_interval(failures: int, n: int, confidence: float = 0.95) -> tuple[float, float] | None:
    """Wilson score interval of a binomial rate; ``None`` when ``n == 0``.

    Parameters
    ----------
    failures
        Number of failures.
    n
        Number of rollouts.
    confidence
        Two-sided coverage, 0.95 by default.
    """
    if n <= 0:
        return None
    # ndtri is the normal quantile scipy.stats.norm.ppf evaluates; scipy.special imports in
    # a third of scipy.stats's time, which every run's analysis would pay for this one number
    from scipy.special import ndtri

    z = float(ndtri(0.5 + confidence / 2))
    p = failures / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # Rounding must not push the bounds past the estimate: exactly 0 at k = 0, 1 at k = n.
    return (max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half)))
