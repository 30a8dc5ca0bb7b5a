"""The window scan against brute-force loops over every window and every permutation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pytest_pbs.core.stats.selection import (
    permuted_cell_failures,
    window_membership,
    window_scan,
)

TIE = 1e-9


def reference_llr(c_in: int, n_in: int, c_out: int, n_out: int) -> float:
    """METHOD's one-sided Bernoulli LLR in plain float64 (0 log 0 = 0)."""

    def log_l(k: int, n: int, q: float) -> float:
        return (k * math.log(q) if k else 0.0) + ((n - k) * math.log(1 - q) if n - k else 0.0)

    if n_in == 0 or n_out == 0 or not c_in / n_in > c_out / n_out:
        return 0.0
    p = (c_in + c_out) / (n_in + n_out)
    return (
        log_l(c_in, n_in, c_in / n_in)
        + log_l(c_out, n_out, c_out / n_out)
        - log_l(c_in + c_out, n_in + n_out, p)
    )


def brute_force_windows(
    failures: np.ndarray, counts: np.ndarray, n: int, max_window: int
) -> list[tuple[int, int, int, int, float]]:
    """Every h x w window (h, w <= W) by nested loops, with its LLR, in descending LLR.

    Ties keep the enumeration order h, w, row, col (the implementation's window order).
    """
    f = failures.reshape(n, n)
    k = counts.reshape(n, n)
    c_total, n_total = int(f.sum()), int(k.sum())
    windows = []
    for h in range(1, min(max_window, n) + 1):
        for w in range(1, min(max_window, n) + 1):
            for r in range(n - h + 1):
                for c in range(n - w + 1):
                    c_in = n_in = 0
                    for rr in range(r, r + h):
                        for cc in range(c, c + w):
                            c_in += int(f[rr, cc])
                            n_in += int(k[rr, cc])
                    value = reference_llr(c_in, n_in, c_total - c_in, n_total - n_in)
                    windows.append((r, c, h, w, value))
    order = sorted(range(len(windows)), key=lambda i: (-windows[i][4], i))
    return [windows[i] for i in order]


def brute_force_max_window_llr(
    failures: np.ndarray, counts: np.ndarray, n: int, max_window: int
) -> float:
    """Largest window LLR, by brute force."""
    return max(v for *_, v in brute_force_windows(failures, counts, n, max_window))


def test_window_count_and_membership_are_every_rectangle() -> None:
    for n in (1, 2, 5, 7):
        for w in (1, 2, 3, 9):
            shapes, membership = window_membership(n, w)
            side = min(w, n)
            expected = sum(
                (n - h + 1) * (n - v + 1) for h in range(1, side + 1) for v in range(1, side + 1)
            )
            assert len(shapes) == expected == membership.shape[0]
            assert membership.shape[1] == n * n
            seen = set()
            for (r, c, h, v), row in zip(shapes.tolist(), membership, strict=True):
                block = np.zeros((n, n))
                block[r : r + h, c : c + v] = 1
                assert np.array_equal(row, block.ravel())
                seen.add((r, c, h, v))
            assert len(seen) == len(shapes)


@st.composite
def scan_inputs(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, int, int]:
    """A small grid, uneven rollouts per cell, arbitrary labels, and a window size."""
    n = draw(st.integers(1, 5))
    per_cell = draw(st.lists(st.integers(0, 6), min_size=n * n, max_size=n * n))
    cells = np.repeat(np.arange(n * n), per_cell)
    labels = np.array(
        draw(st.lists(st.booleans(), min_size=cells.size, max_size=cells.size)), dtype=bool
    )
    return cells, labels, n, draw(st.integers(1, 4))


def brute_p(max_obs: float, maxima: list[float]) -> float:
    """``(1 + #{max_perm >= max_obs}) / (R + 1)`` (ties within rounding count as >=)."""
    exceed = sum(1 for m in maxima if m >= max_obs - TIE * max(1.0, abs(max_obs)))
    return (1 + exceed) / (len(maxima) + 1)


@settings(max_examples=120, deadline=None)
@given(scan_inputs(), st.integers(0, 2**32 - 1))
def test_scan_matches_brute_force_max_and_permutation_p(
    inputs: tuple[np.ndarray, np.ndarray, int, int], seed: int
) -> None:
    cells, labels, n, max_window = inputs
    permutations = 39
    result = window_scan(
        cells,
        labels,
        n,
        max_window=max_window,
        permutations=permutations,
        alpha=0.05,
        rng=np.random.default_rng(seed),
    )
    counts = np.bincount(cells, minlength=n * n)
    failures = np.bincount(cells, weights=labels, minlength=n * n).astype(int)
    max_obs = brute_force_max_window_llr(failures, counts, n, max_window)
    assert result.max_llr == pytest.approx(max_obs, rel=1e-10, abs=1e-12)

    # Same generator, same permuted count matrices; maxima brute-forced window by window.
    permuted = permuted_cell_failures(
        cells, int(labels.sum()), n * n, permutations, np.random.default_rng(seed)
    )
    maxima = [
        brute_force_max_window_llr(row.astype(int), counts, n, max_window) for row in permuted
    ]
    expected_p = brute_p(max_obs, maxima) if max_obs > 0 else 1.0
    assert result.p_value == pytest.approx(expected_p, abs=1e-12)
    assert 0.0 < result.p_value <= 1.0
    assert result.permutations == permutations and result.max_window == max_window


@settings(max_examples=120, deadline=None)
@given(scan_inputs(), st.integers(0, 2**32 - 1), st.sampled_from([0.05, 0.1, 0.25, 0.5]))
def test_significant_selection_is_kulldorff_non_overlapping_rule(
    inputs: tuple[np.ndarray, np.ndarray, int, int], seed: int, alpha: float
) -> None:
    cells, labels, n, max_window = inputs
    permutations = 39
    result = window_scan(
        cells,
        labels,
        n,
        max_window=max_window,
        permutations=permutations,
        alpha=alpha,
        rng=np.random.default_rng(seed),
    )
    counts = np.bincount(cells, minlength=n * n)
    failures = np.bincount(cells, weights=labels, minlength=n * n).astype(int)
    permuted = permuted_cell_failures(
        cells, int(labels.sum()), n * n, permutations, np.random.default_rng(seed)
    )
    maxima = [
        brute_force_max_window_llr(row.astype(int), counts, n, max_window) for row in permuted
    ]

    # Properties: accepted windows are disjoint, each has p <= alpha, and their union is the
    # selection; LLRs descend.
    union = np.zeros((n, n), dtype=bool)
    for window in result.accepted:
        assert window.p_value <= alpha
        assert window.llr > 0
        for r, c in window.cells():
            assert not union[r, c], "accepted windows overlap"
            union[r, c] = True
    assert np.array_equal(union, result.selected)
    llrs = [w.llr for w in result.accepted]
    assert llrs == sorted(llrs, reverse=True)

    # Reference: greedy rule on the brute-force windows (descending LLR, ties by window order).
    expected: list[tuple[int, int, int, int]] = []
    taken = np.zeros((n, n), dtype=bool)
    for r, c, h, w, value in brute_force_windows(failures, counts, n, max_window):
        if value <= 0 or brute_p(value, maxima) > alpha:
            continue
        block = np.zeros((n, n), dtype=bool)
        block[r : r + h, c : c + w] = True
        if (taken & block).any():
            continue
        taken |= block
        expected.append((r, c, h, w))
    assert np.array_equal(taken, result.selected)
    assert [(w.row, w.col, w.height, w.width) for w in result.accepted] == expected


def test_permuted_counts_keep_totals_and_cell_sizes() -> None:
    rng = np.random.default_rng(5)
    cells = np.repeat(np.arange(9), [1, 2, 3, 4, 5, 6, 7, 8, 9])
    permuted = permuted_cell_failures(cells, 12, 9, 2000, rng)
    sizes = np.bincount(cells, minlength=9)
    assert permuted.shape == (2000, 9)
    assert (permuted.sum(axis=1) == 12).all()
    assert (permuted <= sizes).all() and (permuted >= 0).all()
    # Hypergeometric mean: 12 * size / 45 per cell.
    mean = permuted.mean(axis=0)
    sd = np.sqrt(12 * sizes / 45 * (1 - sizes / 45) * (45 - 12) / 44 / 2000)
    assert np.all(np.abs(mean - 12 * sizes / 45) < 5 * sd + 1e-12)


def test_permuted_counts_edges() -> None:
    cells = np.array([0, 0, 1, 3])
    rng = np.random.default_rng(0)
    assert not permuted_cell_failures(cells, 0, 4, 5, rng).any()
    assert permuted_cell_failures(cells, 4, 4, 3, rng).tolist() == [[2, 1, 0, 1]] * 3
    assert permuted_cell_failures(cells, 2, 4, 0, rng).shape == (0, 4)


def test_no_permutations_means_p_one_and_nothing_accepted() -> None:
    cells = np.repeat(np.arange(9), 10)
    labels = cells == 4
    result = window_scan(
        cells, labels, 3, max_window=2, permutations=0, rng=np.random.default_rng(0)
    )
    assert result.p_value == 1.0 and result.accepted == () and not result.selected.any()
    assert result.max_llr > 0 and math.isinf(result.critical_llr)


def test_no_failures_gives_p_one() -> None:
    cells = np.repeat(np.arange(49), 20)
    result = window_scan(
        cells, np.zeros(980, bool), 7, permutations=99, rng=np.random.default_rng(0)
    )
    assert result.p_value == 1.0 and result.max_llr == 0.0 and not result.selected.any()


def test_planted_hot_spot_is_found_and_scan_is_reproducible(synthetic_failure_field) -> None:
    rates = np.full((7, 7), 0.1)
    rates[2:4, 4:6] = 0.7
    cells, labels = synthetic_failure_field(rates, 20, np.random.default_rng(11))
    first = window_scan(cells, labels, 7, permutations=199, rng=np.random.default_rng(3))
    again = window_scan(cells, labels, 7, permutations=199, rng=np.random.default_rng(3))
    assert first.p_value == pytest.approx(1 / 200)
    assert first.p_value <= first.alpha
    assert first.accepted[0].llr == first.max_llr
    assert first.selected[2:4, 4:6].all()
    assert (first.p_value, first.max_llr, first.accepted) == (
        again.p_value,
        again.max_llr,
        again.accepted,
    )
    assert np.array_equal(first.selected, again.selected)
