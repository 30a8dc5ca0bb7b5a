"""Global Moran's I over a grid with binary rook (4-neighbour) weights, and its permutation test.

Only the cells in ``mask`` take part (by default all): a cell without rollouts, or without a
feasible placement, has no LLR to speak of, so it is dropped from the weights instead of being
counted as a zero. ``w_ij = 1`` for two included cells sharing an edge, else 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

#: Permutations per chunk of the permutation test (bounded memory on large grids).
_CHUNK = 128
#: Permuted I within this relative distance of the observed one count as ``>=`` (float noise).
_TIE = 1e-9


def rook_pairs(mask: npt.ArrayLike) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Unordered rook-neighbour pairs of included cells, as indices into the included cells
    (row-major order)."""
    keep = np.asarray(mask, dtype=bool)
    index = np.full(keep.shape, -1, dtype=np.int64)
    index[keep] = np.arange(int(keep.sum()))
    vertical = keep[1:, :] & keep[:-1, :]
    horizontal = keep[:, 1:] & keep[:, :-1]
    first = np.concatenate([index[:-1, :][vertical], index[:, :-1][horizontal]])
    second = np.concatenate([index[1:, :][vertical], index[:, 1:][horizontal]])
    return first, second


def _prepare(
    values: npt.ArrayLike, mask: npt.ArrayLike | None
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64], npt.NDArray[np.int64]] | None:
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"morans_i needs a 2-D grid of values, got shape {x.shape}")
    keep = np.ones(x.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    included = x[keep]
    first, second = rook_pairs(keep)
    if first.size == 0 or included.size < 2:
        return None
    z = included - included.mean()
    if float((z * z).sum()) <= 1e-12 * max(1.0, float(np.abs(included).max()) ** 2):
        return None
    return z, first, second


def _statistic(
    z: npt.NDArray[np.float64], first: npt.NDArray[np.int64], second: npt.NDArray[np.int64]
) -> npt.NDArray[np.float64]:
    """I for each row of ``z`` (``(..., m)`` centred values)."""
    cross = 2.0 * (z[..., first] * z[..., second]).sum(axis=-1)
    return np.asarray(
        (z.shape[-1] / (2.0 * first.size)) * cross / (z * z).sum(axis=-1), dtype=np.float64
    )


def morans_i(values: npt.ArrayLike, mask: npt.ArrayLike | None = None) -> float | None:
    """Global Moran's I of an ``H x W`` grid with binary rook weights among the ``mask`` cells.

    ``I = (n / S0) * sum_ij w_ij (x_i - xbar)(x_j - xbar) / sum_i (x_i - xbar)^2`` over the
    ``n`` included cells, ``xbar`` their mean, ``S0 = sum_ij w_ij``.

    Returns
    -------
    float or None
        ``None`` when the included values are constant (I undefined) or no two included
        cells are neighbours.
    """
    prepared = _prepare(values, mask)
    if prepared is None:
        return None
    return float(_statistic(*prepared))


@dataclass(frozen=True)
class MoranTest:
    """Moran's I with its permutation p-value.

    Attributes
    ----------
    i : float
        Observed I.
    p_value : float
        esda's folded ``p_sim``: ``(larger + 1) / (R + 1)`` with ``larger = #{I_perm >= I}``,
        replaced by ``R - larger`` when that is smaller (the tail on the observed side, so
        about twice as liberal as either one-sided test); kept for old reports.
    permutations : int
        ``R``.
    p_clustering : float
        The one-sided clustering p-value ``(1 + #{I_perm >= I}) / (R + 1)``: an exact Monte
        Carlo test of "no positive spatial autocorrelation" (values exchangeable over the
        included cells) against clustering of high (or of low) values.
    """

    i: float
    p_value: float
    permutations: int
    p_clustering: float = float("nan")


def moran_test(
    values: npt.ArrayLike,
    mask: npt.ArrayLike | None = None,
    *,
    permutations: int = 999,
    rng: np.random.Generator,
) -> MoranTest | None:
    """Moran's I and its permutation p-value; ``None`` where I is undefined or ``R = 0``."""
    prepared = _prepare(values, mask)
    if prepared is None or permutations <= 0:
        return None
    z, first, second = prepared
    observed = float(_statistic(z, first, second))
    simulated = np.empty(permutations)
    for start in range(0, permutations, _CHUNK):
        size = min(_CHUNK, permutations - start)
        shuffled = rng.permuted(np.tile(z, (size, 1)), axis=1)
        simulated[start : start + size] = _statistic(shuffled, first, second)
    larger = int((simulated >= observed - _TIE * max(1.0, abs(observed))).sum())
    exact = int((simulated >= observed).sum())  # esda's comparison, for the folded value
    folded = min(exact, permutations - exact)
    return MoranTest(
        i=observed,
        p_value=(folded + 1.0) / (permutations + 1.0),
        permutations=permutations,
        p_clustering=(larger + 1.0) / (permutations + 1.0),
    )
