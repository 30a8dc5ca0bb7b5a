"""Localisation metrics (precision, recall, F1, IoU) against a brute-force count."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pytest_pbs.core.stats.metrics import localisation, predicted_fine_cells


def brute_force_scores(selected: np.ndarray, reference: np.ndarray) -> tuple[float, ...]:
    """Map every fine centre to its coarse cell exactly (fractions), then count."""
    n_rows, n_cols = selected.shape
    h, w = reference.shape
    tp = fp = fn = 0
    for i in range(h):
        for j in range(w):
            row = min(math.floor((Fraction(2 * i + 1, 2 * h)) * n_rows), n_rows - 1)
            col = min(math.floor((Fraction(2 * j + 1, 2 * w)) * n_cols), n_cols - 1)
            predicted, truth = bool(selected[row, col]), bool(reference[i, j])
            tp += predicted and truth
            fp += predicted and not truth
            fn += truth and not predicted
    if tp + fp + fn == 0:
        return (1.0, 1.0, 1.0, 1.0)
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return (precision, recall, f1, tp / (tp + fp + fn))


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 7).flatmap(lambda n: arrays(np.bool_, (n, n))),
    st.tuples(st.integers(1, 30), st.integers(1, 30)).flatmap(lambda s: arrays(np.bool_, s)),
)
def test_matches_brute_force_on_random_masks(selected: np.ndarray, reference: np.ndarray) -> None:
    got = localisation(selected, reference)
    expected = brute_force_scores(selected, reference)
    assert (got.precision, got.recall, got.f1, got.iou) == pytest.approx(expected, abs=1e-12)
    for value in (got.precision, got.recall, got.f1, got.iou):
        assert 0.0 <= value <= 1.0


def test_empty_prediction_has_precision_zero_not_nan() -> None:
    reference = np.zeros((28, 28), dtype=bool)
    reference[4:8, 4:8] = True
    got = localisation(np.zeros((7, 7), dtype=bool), reference)
    assert (got.precision, got.recall, got.f1, got.iou) == (0.0, 0.0, 0.0, 0.0)


def test_both_empty_scores_one_and_perfect_match_scores_one() -> None:
    assert localisation(np.zeros((7, 7), bool), np.zeros((14, 14), bool)).f1 == 1.0
    coarse = np.zeros((7, 7), dtype=bool)
    coarse[2:4, 5] = True
    fine = np.kron(coarse, np.ones((4, 4), dtype=bool))  # the same region on a 28x28 grid
    got = localisation(coarse, fine)
    assert (got.precision, got.recall, got.f1, got.iou) == (1.0, 1.0, 1.0, 1.0)


def test_fine_centres_use_row_zero_smallest_y() -> None:
    coarse = np.zeros((2, 2), dtype=bool)
    coarse[0, 1] = True  # small y, large x
    predicted = predicted_fine_cells(coarse, (4, 4))
    expected = np.zeros((4, 4), dtype=bool)
    expected[0:2, 2:4] = True
    assert np.array_equal(predicted, expected)


def test_half_overlap_values() -> None:
    coarse = np.zeros((2, 2), dtype=bool)
    coarse[0, :] = True  # predicts the bottom half
    reference = np.zeros((4, 4), dtype=bool)
    reference[1:3, :] = True  # the middle band
    got = localisation(coarse, reference)
    assert (got.precision, got.recall, got.iou) == (0.5, 0.5, pytest.approx(1 / 3))
    assert got.f1 == pytest.approx(0.5)
