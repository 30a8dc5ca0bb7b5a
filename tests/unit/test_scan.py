"""The window scan against brute-force loops over every window and every permutation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pytest_pbs.core.stats.selection import (
    check_permutations,
    critical_index,
    permuted_cell_failures,
    scan_counts,
    window_llrs,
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


def test_window_llrs_are_every_rectangle_in_scan_order() -> None:
    rng = np.random.default_rng(4)
    for n in (1, 2, 5, 7):
        for w in (1, 2, 3, 9):
            counts = rng.integers(0, 6, size=(n, n))
            failures = rng.binomial(counts, 0.3)
            shapes, values = window_llrs(counts, failures, w)
            side = min(w, n)
            expected = sum(
                (n - h + 1) * (n - v + 1) for h in range(1, side + 1) for v in range(1, side + 1)
            )
            assert len(shapes) == expected == values.size
            brute = {
                (r, c, h, v): value
                for r, c, h, v, value in brute_force_windows(failures, counts, n, w)
            }
            assert len({tuple(s) for s in shapes.tolist()}) == expected
            for shape, value in zip(shapes.tolist(), values.tolist(), strict=True):
                assert value == pytest.approx(brute[tuple(shape)], rel=1e-10, abs=1e-12)
            # The enumeration order is h, w, then row-major (ties resolve as before).
            keys = [(h, v, r, c) for r, c, h, v in shapes.tolist()]
            assert keys == sorted(keys)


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


@pytest.mark.slow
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
        counts, int(labels.sum()), permutations, np.random.default_rng(seed)
    )
    maxima = [
        brute_force_max_window_llr(row.astype(int), counts, n, max_window) for row in permuted
    ]
    expected_p = brute_p(max_obs, maxima) if max_obs > 0 else 1.0
    assert result.p_value == pytest.approx(expected_p, abs=1e-12)
    assert 0.0 < result.p_value <= 1.0
    assert result.permutations == permutations and result.max_window == max_window


def brute_force_iterative(
    failures: np.ndarray,
    counts: np.ndarray,
    n: int,
    max_window: int,
    permutations: int,
    alpha: float,
    rng: np.random.Generator,
) -> list[tuple[int, int, int, int]]:
    """The iterative rule by loops: best window, remove its cells and their rollouts, rescan."""
    removed = np.zeros(n * n, dtype=bool)
    accepted: list[tuple[int, int, int, int]] = []
    while True:
        k = np.where(removed, 0, counts)
        f = np.where(removed, 0, failures)
        windows = [
            (r, c, h, w, value)
            for r, c, h, w, value in brute_force_windows(f, k, n, max_window)
            if not removed.reshape(n, n)[r : r + h, c : c + w].any()
        ]
        best = windows[0] if windows else None
        if best is None or best[4] <= 0:
            return accepted
        permuted = permuted_cell_failures(k, int(f.sum()), permutations, rng)
        maxima = []
        for row in permuted:
            values = [
                value
                for r, c, h, w, value in brute_force_windows(row.astype(int), k, n, max_window)
                if not removed.reshape(n, n)[r : r + h, c : c + w].any()
            ]
            maxima.append(max(values, default=0.0))
        if brute_p(best[4], maxima) > alpha:
            return accepted
        r, c, h, w, _ = best
        accepted.append((r, c, h, w))
        block = np.zeros((n, n), dtype=bool)
        block[r : r + h, c : c + w] = True
        removed |= block.ravel()


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(scan_inputs(), st.integers(0, 2**32 - 1), st.sampled_from([0.05, 0.1, 0.25, 0.5]))
def test_secondary_windows_come_from_rescans_without_the_earlier_ones(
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
    expected = brute_force_iterative(
        failures, counts, n, max_window, permutations, alpha, np.random.default_rng(seed)
    )
    assert [(w.row, w.col, w.height, w.width) for w in result.accepted] == expected
    union = np.zeros((n, n), dtype=bool)
    for window in result.accepted:
        assert window.p_value <= alpha and window.llr > 0
        for r, c in window.cells():
            assert not union[r, c], "accepted windows overlap"
            union[r, c] = True
    # Selected: the accepted windows' cells that hold rollouts, never an empty cell.
    assert np.array_equal(union & (counts.reshape(n, n) > 0), result.selected)


def test_permuted_counts_keep_totals_and_cell_sizes() -> None:
    rng = np.random.default_rng(5)
    sizes = np.array([1, 2, 3, 4, 5, 6, 7, 8, 9])
    permuted = permuted_cell_failures(sizes, 12, 2000, rng)
    assert permuted.shape == (2000, 9)
    assert (permuted.sum(axis=1) == 12).all()
    assert (permuted <= sizes).all() and (permuted >= 0).all()
    # Hypergeometric mean: 12 * size / 45 per cell.
    mean = permuted.mean(axis=0)
    sd = np.sqrt(12 * sizes / 45 * (1 - sizes / 45) * (45 - 12) / 44 / 2000)
    assert np.all(np.abs(mean - 12 * sizes / 45) < 5 * sd + 1e-12)


def test_permuted_counts_edges() -> None:
    counts = np.array([2, 1, 0, 1])
    rng = np.random.default_rng(0)
    assert not permuted_cell_failures(counts, 0, 5, rng).any()
    assert permuted_cell_failures(counts, 4, 3, rng).tolist() == [[2, 1, 0, 1]] * 3
    assert permuted_cell_failures(counts, 2, 0, rng).shape == (0, 4)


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
    empty = window_scan(
        cells[cells != 2 * 7 + 4],
        labels[cells != 2 * 7 + 4],
        7,
        permutations=199,
        rng=np.random.default_rng(3),
    )
    assert not empty.selected[2, 4]  # a cell without rollouts is never a blind-spot cell
    assert (first.p_value, first.max_llr, first.accepted) == (
        again.p_value,
        again.max_llr,
        again.accepted,
    )
    assert np.array_equal(first.selected, again.selected)


def test_permuted_counts_match_label_permutations_in_distribution() -> None:
    """Multivariate hypergeometric cell counts vs permuting an R x n label array (the old way)."""
    from scipy.stats import chisquare

    sizes = np.array([3, 0, 5, 2])
    cells = np.repeat(np.arange(4), sizes)
    rng = np.random.default_rng(1)
    ours = permuted_cell_failures(sizes, 4, 4000, rng)
    labels = np.zeros(cells.size, dtype=bool)
    labels[:4] = True
    theirs = np.array(
        [np.bincount(cells[rng.permutation(labels)], minlength=4) for _ in range(4000)]
    )
    keys = sorted({tuple(r) for r in ours.tolist()} | {tuple(r) for r in theirs.tolist()})
    a = np.array([sum(tuple(r) == k for r in ours.tolist()) for k in keys])
    b = np.array([sum(tuple(r) == k for r in theirs.tolist()) for k in keys])
    assert chisquare(a + 0.5, (b + 0.5) / (b + 0.5).sum() * (a + 0.5).sum()).pvalue > 1e-3


def test_critical_llr_is_the_threshold_of_the_acceptance_rule() -> None:
    rates = np.full((7, 7), 0.15)
    rates[3:5, 3:5] = 0.45
    rng = np.random.default_rng(2)
    counts = np.full((7, 7), 20)
    failures = rng.binomial(counts, rates)
    for permutations, alpha in ((999, 0.05), (199, 0.05), (99, 0.1), (19, 0.05)):
        result = scan_counts(
            counts, failures, permutations=permutations, alpha=alpha, rng=np.random.default_rng(5)
        )
        from pytest_pbs.core.stats.selection import permutation_maxima

        maxima = permutation_maxima(counts, failures, 3, permutations, np.random.default_rng(5))
        index = permutations - math.floor(alpha * (permutations + 1) + 1e-9)
        assert critical_index(permutations, alpha) == index
        assert result.critical_llr == maxima[index]
        # p <= alpha exactly when the LLR exceeds the critical value.
        assert (result.p_value <= alpha) == (result.max_llr > result.critical_llr)


def test_permutations_that_can_never_reach_alpha_are_refused() -> None:
    assert check_permutations(999, 0.05) is None
    assert check_permutations(19, 0.05) is None
    assert check_permutations(0, 0.05) is None
    for r in (1, 10, 18):
        message = check_permutations(r, 0.05)
        assert message is not None and f"R = {r}" in message and "alpha = 0.05" in message
    assert check_permutations(9, 0.1) is None and check_permutations(8, 0.1) is not None


@pytest.mark.slow
def test_same_windows_and_p_values_in_distribution_as_the_old_scan() -> None:
    """The summed-area scan against the kept brute-force implementation (tests/unit)."""
    from reference_scan import reference_window_scan

    old_p, new_p = [], []
    for index in range(150):
        rng = np.random.default_rng([9, index])
        cells = np.repeat(np.arange(49), 12)
        labels = rng.random(cells.size) < 0.2
        old = reference_window_scan(
            cells, labels, 7, permutations=99, rng=np.random.default_rng([1, index])
        )
        new = window_scan(cells, labels, 7, permutations=99, rng=np.random.default_rng([2, index]))
        assert new.max_llr == old.max_llr  # identical floats: same sums, same LLR code
        if old.accepted and new.accepted:
            assert new.accepted[0].cells() == old.accepted[0].cells()
        old_p.append(old.p_value)
        new_p.append(new.p_value)
    from scipy.stats import ks_2samp

    assert ks_2samp(old_p, new_p).pvalue > 1e-3
