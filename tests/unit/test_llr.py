"""The Bernoulli scan LLR against a brute-force float64 transcription of docs/method.md §3."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pytest_pbs.core.stats.llr import cell_llr, log_likelihood, scan_llr, set_llr


def reference_log_l(k: int, n: int, q: float) -> float:
    """``k log q + (n - k) log(1 - q)`` with ``0 log 0 = 0``, in plain float64."""
    total = 0.0
    if k > 0:
        total += k * math.log(q)
    if n - k > 0:
        total += (n - k) * math.log(1.0 - q)
    return total


def reference_llr(c_in: int, n_in: int, c_out: int, n_out: int) -> float:
    """METHOD's one-sided LLR, written independently of the implementation."""
    if n_in == 0 or n_out == 0:
        return 0.0
    p_in, p_out = c_in / n_in, c_out / n_out
    if not p_in > p_out:
        return 0.0
    p = (c_in + c_out) / (n_in + n_out)
    return (
        reference_log_l(c_in, n_in, p_in)
        + reference_log_l(c_out, n_out, p_out)
        - reference_log_l(c_in + c_out, n_in + n_out, p)
    )


def reference_set_llr(mask: np.ndarray, failures: np.ndarray, counts: np.ndarray) -> float:
    """Brute force: loop over cells to total the inside and outside of the set."""
    c_in = n_in = c_out = n_out = 0
    for index in range(mask.size):
        f, n = int(failures.flat[index]), int(counts.flat[index])
        if mask.flat[index]:
            c_in, n_in = c_in + f, n_in + n
        else:
            c_out, n_out = c_out + f, n_out + n
    return reference_llr(c_in, n_in, c_out, n_out)


@st.composite
def count_grids(draw: st.DrawFn, max_side: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random grid of (failures, counts) and a random cell set on it."""
    side = draw(st.integers(1, max_side))
    size = side * side
    counts = np.array(draw(st.lists(st.integers(0, 30), min_size=size, max_size=size)))
    fractions = draw(st.lists(st.floats(0, 1), min_size=size, max_size=size))
    failures = np.array([round(f * n) for f, n in zip(fractions, counts, strict=True)])
    mask = np.array(draw(st.lists(st.booleans(), min_size=size, max_size=size)))
    shape = (side, side)
    return failures.reshape(shape), counts.reshape(shape), mask.reshape(shape)


@settings(max_examples=200, deadline=None)
@given(count_grids())
def test_set_llr_matches_brute_force(grid: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    failures, counts, mask = grid
    expected = reference_set_llr(mask, failures, counts)
    assert set_llr(mask, failures, counts) == pytest.approx(expected, rel=1e-10, abs=1e-10)


@settings(max_examples=200, deadline=None)
@given(count_grids())
def test_cell_llr_is_llr_of_each_single_cell(
    grid: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> None:
    failures, counts, _ = grid
    scores = cell_llr(failures, counts)
    assert scores.shape == failures.shape
    for index in range(failures.size):
        single = np.zeros(failures.size, dtype=bool)
        single[index] = True
        expected = reference_set_llr(single.reshape(failures.shape), failures, counts)
        assert scores.flat[index] == pytest.approx(expected, rel=1e-10, abs=1e-10)


@settings(max_examples=300, deadline=None)
@given(
    st.integers(0, 200).flatmap(lambda n_in: st.tuples(st.integers(0, n_in), st.just(n_in))),
    st.integers(0, 200).flatmap(lambda n_out: st.tuples(st.integers(0, n_out), st.just(n_out))),
)
def test_llr_nonnegative_and_zero_unless_inside_rate_higher(
    inside: tuple[int, int], outside: tuple[int, int]
) -> None:
    (c_in, n_in), (c_out, n_out) = inside, outside
    value = float(scan_llr(c_in, n_in, c_in + c_out, n_in + n_out))
    assert value >= 0.0
    assert value == pytest.approx(reference_llr(c_in, n_in, c_out, n_out), rel=1e-10, abs=1e-10)
    if n_in == 0 or n_out == 0 or c_in * n_out <= c_out * n_in:
        assert value == 0.0
    else:
        assert value > 0.0


def test_known_value_by_hand() -> None:
    # 10/20 inside vs 10/80 outside, pooled 20/100.
    expected = (
        10 * math.log(0.5)
        + 10 * math.log(0.5)
        + 10 * math.log(0.125)
        + 70 * math.log(0.875)
        - 20 * math.log(0.2)
        - 80 * math.log(0.8)
    )
    assert float(scan_llr(10, 20, 20, 100)) == pytest.approx(expected, rel=1e-12)


def test_equal_rates_give_zero_and_lower_inside_rate_gives_zero() -> None:
    assert float(scan_llr(2, 10, 10, 50)) == 0.0  # 0.2 inside, 0.2 outside
    assert float(scan_llr(1, 10, 20, 50)) == 0.0  # 0.1 inside, 0.475 outside


def test_empty_set_and_empty_complement_give_zero() -> None:
    assert float(scan_llr(0, 0, 5, 20)) == 0.0
    assert float(scan_llr(5, 20, 5, 20)) == 0.0
    assert float(scan_llr(0, 0, 0, 0)) == 0.0


def test_log_likelihood_edges() -> None:
    assert log_likelihood([0, 5, 0], [0, 5, 7]).tolist() == [0.0, 0.0, 0.0]
    assert float(log_likelihood(3, 12)) == pytest.approx(
        3 * math.log(0.25) + 9 * math.log(0.75), rel=1e-12
    )


def test_scan_llr_broadcasts() -> None:
    c_in = np.array([[0, 5], [10, 20]])
    n_in = np.full((2, 2), 20)
    values = scan_llr(c_in, n_in, 30, 200)
    assert values.shape == (2, 2)
    for (i, j), c in np.ndenumerate(c_in):
        assert values[i, j] == pytest.approx(reference_llr(int(c), 20, 30 - int(c), 180), abs=1e-12)
