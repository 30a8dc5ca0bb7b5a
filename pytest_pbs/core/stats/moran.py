"""Global Moran's I over a grid with binary rook (4-neighbour) weights."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def morans_i(values: npt.ArrayLike) -> float | None:
    """Global Moran's I of an ``N x N`` (or ``H x W``) grid with binary rook weights.

    ``I = (|G| / W) * sum_ij w_ij (x_i - xbar)(x_j - xbar) / sum_i (x_i - xbar)^2`` with
    ``w_ij = 1`` for cells sharing an edge and ``W = sum_ij w_ij``.

    Returns
    -------
    float or None
        ``None`` when the values are constant (I undefined) or the grid has no neighbours.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"morans_i needs a 2-D grid of values, got shape {x.shape}")
    z = x - x.mean()
    denominator = float((z * z).sum())
    # Each unordered neighbour pair appears twice in sum_ij, hence the factor 2.
    cross = 2.0 * float((z[1:, :] * z[:-1, :]).sum() + (z[:, 1:] * z[:, :-1]).sum())
    h, w = x.shape
    total_weight = 2.0 * ((h - 1) * w + h * (w - 1))
    if total_weight == 0 or denominator <= 1e-12 * max(1.0, float(np.abs(x).max()) ** 2):
        return None
    return (x.size / total_weight) * cross / denominator
