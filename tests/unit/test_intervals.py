"""Wilson intervals against scipy's ``binomtest(...).proportion_ci(method="wilson")``."""

from __future__ import annotations

import pytest
from scipy.stats import binomtest

from pytest_pbs.core.stats.intervals import wilson_interval

CASES = [
    (k, n) for n in (1, 2, 5, 20, 37, 100, 980) for k in sorted({0, 1, n // 3, n // 2, n - 1, n})
]


@pytest.mark.parametrize(("k", "n"), CASES)
@pytest.mark.parametrize("confidence", [0.95, 0.9, 0.99])
def test_matches_scipy(k: int, n: int, confidence: float) -> None:
    expected = binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    low, high = wilson_interval(k, n, confidence)  # type: ignore[misc]
    assert low == pytest.approx(expected.low, abs=1e-12)
    assert high == pytest.approx(expected.high, abs=1e-12)
    assert 0.0 <= low <= k / n <= high <= 1.0


def test_no_rollouts_gives_none() -> None:
    assert wilson_interval(0, 0) is None


def test_known_value() -> None:
    # 4 failures in 20, 95%: the textbook Wilson interval (0.0807, 0.4160).
    low, high = wilson_interval(4, 20)  # type: ignore[misc]
    assert (round(low, 4), round(high, 4)) == (0.0807, 0.4160)
