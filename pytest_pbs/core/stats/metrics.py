"""Localisation metrics of a selection against a reference region on a finer grid."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Localisation:
    """Precision, recall, F1 and IoU over the fine reference cells.

    Attributes
    ----------
    precision, recall, f1, iou : float
        In ``[0, 1]``. An empty prediction against a non-empty reference has precision 0;
        an empty prediction against an empty reference scores 1 on all four.
    """

    precision: float
    recall: float
    f1: float
    iou: float


def predicted_fine_cells(
    selected: npt.ArrayLike, fine_shape: tuple[int, int]
) -> npt.NDArray[np.bool_]:
    """Fine cells whose centre lies in a selected coarse cell.

    Both grids cover the same workspace; row 0 is the smallest y on both.

    Parameters
    ----------
    selected
        Boolean ``N x N`` coarse selection.
    fine_shape
        ``(H, W)`` of the reference grid.
    """
    coarse = np.asarray(selected, dtype=bool)
    n_rows, n_cols = coarse.shape
    h, w = fine_shape
    centre_rows = np.minimum(((np.arange(h) + 0.5) / h * n_rows).astype(int), n_rows - 1)
    centre_cols = np.minimum(((np.arange(w) + 0.5) / w * n_cols).astype(int), n_cols - 1)
    return coarse[np.ix_(centre_rows, centre_cols)]


def localisation(selected: npt.ArrayLike, reference: npt.ArrayLike) -> Localisation:
    """Score a coarse selection against a boolean fine reference region.

    Parameters
    ----------
    selected
        Boolean ``N x N`` coarse selection.
    reference
        Boolean ``H x W`` reference region (row 0 = smallest y).
    """
    truth = np.asarray(reference, dtype=bool)
    predicted = predicted_fine_cells(selected, (truth.shape[0], truth.shape[1]))
    tp = float((predicted & truth).sum())
    fp = float((predicted & ~truth).sum())
    fn = float((~predicted & truth).sum())
    if tp + fp + fn == 0:
        return Localisation(1.0, 1.0, 1.0, 1.0)
    precision = tp / (tp + fp) if tp + fp > 0 else 0.0
    recall = tp / (tp + fn) if tp + fn > 0 else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return Localisation(precision, recall, f1, tp / (tp + fp + fn))
