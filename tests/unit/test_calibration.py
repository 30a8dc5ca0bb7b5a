"""Calibration of the scan gate: on flat fields it fires at about alpha."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binom

from pytest_pbs.core.stats.selection import window_scan

ALPHA = 0.05
RUNS = 300
PERMUTATIONS = 199


def gate_rate(field, max_window: int, seed: int) -> float:
    """Fraction of seeded flat-field runs (p = 0.2, 7x7, K = 20) with scan p <= alpha."""
    root = np.random.SeedSequence(seed)
    fired = 0
    for child in root.spawn(RUNS):
        field_seq, perm_seq = child.spawn(2)
        cells, labels = field(np.full((7, 7), 0.2), 20, np.random.default_rng(field_seq))
        result = window_scan(
            cells,
            labels,
            7,
            max_window=max_window,
            permutations=PERMUTATIONS,
            alpha=ALPHA,
            rng=np.random.default_rng(perm_seq),
        )
        fired += result.p_value <= ALPHA
    return fired / RUNS


@pytest.mark.slow  # ~5-10 s for W = 3 on a shared 2-core machine
@pytest.mark.parametrize("max_window", [3, 1])
def test_flat_field_gate_fires_at_about_alpha(synthetic_failure_field, max_window: int) -> None:
    rate = gate_rate(synthetic_failure_field, max_window, seed=20240 + max_window)
    # Under the null the permutation test is exact (p <= alpha with probability alpha up to
    # ties); accept the central 99.8% of Binomial(RUNS, alpha).
    low = binom.ppf(0.001, RUNS, ALPHA) / RUNS
    high = binom.ppf(0.999, RUNS, ALPHA) / RUNS
    assert low >= 0.01 and high <= 0.10
    assert low <= rate <= high, f"gate fired in {rate:.3f} of flat runs (alpha {ALPHA})"


def test_gate_is_not_trivially_silent(synthetic_failure_field) -> None:
    # The same harness on a field with a planted blind spot fires nearly always, so the
    # calibration test above could fail on a broken scan.
    rates = np.full((7, 7), 0.15)
    rates[1:3, 1:3] += 0.4
    cells, labels = synthetic_failure_field(rates, 20, np.random.default_rng(0))
    result = window_scan(
        cells, labels, 7, permutations=PERMUTATIONS, alpha=ALPHA, rng=np.random.default_rng(1)
    )
    assert result.p_value <= ALPHA
