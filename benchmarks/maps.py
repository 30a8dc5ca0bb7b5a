"""Synthetic truth maps: test doubles for the search comparison, NOT outcomes of any policy.

Each map is a 14 x 14 array of true failure probabilities over the workspace (row 0 = smallest
y), the resolution of the paper's exhaustive ground-truth grid (twice the 7 x 7 search grid,
so a search cell covers 2 x 2 truth cells). Background failure rate 0.15 (the low end of the
paper's FRs); blind spots are flat plateaus at 0.6-0.8. The plateaus are discs and a band
placed off the search grid's cell lines, as a real blind spot would be, so partially covered
search cells exist and the best achievable 7 x 7 selection is imperfect (``oracle_f1``).

With ``DELTA = 0.2`` the reference region ``{p >= mean(p) + DELTA}`` is exactly each map's
plateau (checked by :func:`check_maps`).

Maps (fine cells in the plateau; best 7 x 7 selection: cells, F1):

- ``synthetic_one_blob``: disc, centre (6.2, 8.8) fine units, radius 2.7, p = 0.70.
- ``synthetic_two_blobs``: discs at (4, 10) r 2.3 (p = 0.75) and (10.5, 4.5) r 1.6 (p = 0.65).
- ``synthetic_band``: diagonal band ``|y - x - 1| / sqrt(2) <= 2``, p = 0.65.
- ``synthetic_corner_blob``: a small disc at the (xmax, ymax) corner, radius 2.9, p = 0.80.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

SIZE = 14
BASE = 0.15
DELTA = 0.2

FloatMap = npt.NDArray[np.float64]
BoolMap = npt.NDArray[np.bool_]


def _centres() -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    rows, cols = np.mgrid[0:SIZE, 0:SIZE]
    return cols + 0.5, rows + 0.5  # x, y of fine-cell centres in fine-cell units


def _disc(cx: float, cy: float, radius: float) -> BoolMap:
    x, y = _centres()
    return np.asarray((x - cx) ** 2 + (y - cy) ** 2 <= radius**2)


def _paint(*spots: tuple[BoolMap, float]) -> FloatMap:
    truth = np.full((SIZE, SIZE), BASE)
    for mask, p in spots:
        truth[mask] = p
    return truth


def synthetic_one_blob() -> FloatMap:
    """Synthetic: one disc-shaped blind spot straddling four to six search cells."""
    return _paint((_disc(6.2, 8.8, 2.7), 0.70))


def synthetic_two_blobs() -> FloatMap:
    """Synthetic: two disjoint blind spots of different size and strength."""
    return _paint((_disc(4.0, 10.0, 2.3), 0.75), (_disc(10.5, 4.5, 1.6), 0.65))


def synthetic_band() -> FloatMap:
    """Synthetic: a diagonal band across the workspace (about a third of it)."""
    x, y = _centres()
    return _paint((np.abs(y - x - 1.0) / np.sqrt(2.0) <= 2.0, 0.65))


def synthetic_corner_blob() -> FloatMap:
    """Synthetic: a small, strong blind spot in the (xmax, ymax) corner."""
    return _paint((_disc(14.0, 14.0, 2.9), 0.80))


#: The synthetic set of the search comparison, by name.
SYNTHETIC_MAPS: dict[str, Callable[[], FloatMap]] = {
    "one_blob": synthetic_one_blob,
    "two_blobs": synthetic_two_blobs,
    "band": synthetic_band,
    "corner_blob": synthetic_corner_blob,
}


def oracle_f1(reference: BoolMap, n: int = 7) -> tuple[float, int]:
    """Best F1 (and its number of cells) of any ``n x n`` selection against ``reference``.

    Selecting a search cell predicts the fine cells whose centres it holds, so the best
    selection takes the cells in descending order of covered reference cells; every such
    prefix is tried.
    """
    from pytest_pbs.core.stats.metrics import localisation

    h, w = reference.shape
    rows = np.minimum(((np.arange(h) + 0.5) / h * n).astype(int), n - 1)
    cols = np.minimum(((np.arange(w) + 0.5) / w * n).astype(int), n - 1)
    cover = np.zeros((n, n))
    total = np.zeros((n, n))
    np.add.at(cover, (rows[:, None], cols[None, :]), reference)
    np.add.at(total, (rows[:, None], cols[None, :]), 1.0)
    order = np.argsort(-(cover / total).ravel(), kind="stable")
    best = (0.0, 0)
    for m in range(1, n * n + 1):
        selected = np.zeros(n * n, dtype=bool)
        selected[order[:m]] = True
        f1 = localisation(selected.reshape(n, n), reference).f1
        if f1 > best[0]:
            best = (f1, m)
    return best


def check_maps() -> None:
    """Assert every map's reference region at :data:`DELTA` is exactly its plateau."""
    for name, make in SYNTHETIC_MAPS.items():
        truth = make()
        reference = truth >= truth.mean() + DELTA
        if not np.array_equal(reference, truth > BASE):
            raise AssertionError(f"{name}: reference region at delta {DELTA} is not the plateau")


if __name__ == "__main__":
    check_maps()
    for name, make in SYNTHETIC_MAPS.items():
        truth = make()
        ref = truth >= truth.mean() + DELTA
        f1, m = oracle_f1(ref)
        print(f"{name:12s} plateau {int(ref.sum()):3d} fine cells  oracle F1 {f1:.3f} ({m} cells)")
        for row in truth[::-1]:
            print("   " + "".join("#" if v > BASE else "." for v in row))
