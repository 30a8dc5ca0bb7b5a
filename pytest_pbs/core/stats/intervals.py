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
    from scipy.stats import norm  # scipy.stats takes 0.4 s to import: not at plugin load

    z = float(norm.ppf(0.5 + confidence / 2))
    p = failures / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # Rounding must not push the bounds past the estimate: exactly 0 at k = 0, 1 at k = n.
    return (max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half)))
