"""Unseen truth maps: shapes the search strategies were not developed on (test doubles).

Written after the strategies in ``pytest_pbs/core/search/`` were designed, to check that they
generalise beyond ``benchmarks/maps.py``: a ring, an L-shape, two small separated blobs and a
small corner blob. Each is a 14 x 14 array of true failure probabilities over the workspace
(row 0 = smallest y), background 0.15, plateaus placed off the 7 x 7 grid's cell lines. The
reference region is ``{p >= mean(p) + DELTA}`` with ``DELTA = 0.1`` (exactly each plateau,
checked by :func:`check_maps`). These are NOT outcomes of any policy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

SIZE = 14
BASE = 0.15
DELTA = 0.1

FloatMap = npt.NDArray[np.float64]


def _centres() -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    rows, cols = np.mgrid[0:SIZE, 0:SIZE]
    return cols + 0.5, rows + 0.5


def _paint(*spots: tuple[npt.NDArray[np.bool_], float]) -> FloatMap:
    truth = np.full((SIZE, SIZE), BASE)
    for mask, p in spots:
        truth[mask] = p
    return truth


def unseen_ring() -> FloatMap:
    """An annulus (radii 2.3 to 4.1 fine units) around (7.3, 6.8), p = 0.6."""
    x, y = _centres()
    r = np.hypot(x - 7.3, y - 6.8)
    return _paint(((r >= 2.3) & (r <= 4.1), 0.60))


def unseen_l_shape() -> FloatMap:
    """An L: a bar along the bottom and one up the left side, 2.5 fine units wide, p = 0.65."""
    x, y = _centres()
    bottom = (x >= 2.3) & (x <= 9.6) & (y >= 2.3) & (y <= 4.8)
    left = (x >= 2.3) & (x <= 4.8) & (y >= 2.3) & (y <= 11.2)
    return _paint((bottom | left, 0.65))


def unseen_two_small_blobs() -> FloatMap:
    """Two small discs far apart: r 1.6 at (3.4, 10.6), p 0.7; r 1.5 at (10.9, 3.3), p 0.65."""
    x, y = _centres()
    first = np.hypot(x - 3.4, y - 10.6) <= 1.6
    second = np.hypot(x - 10.9, y - 3.3) <= 1.5
    return _paint((first, 0.70), (second, 0.65))


def unseen_small_corner_blob() -> FloatMap:
    """A small disc in the (xmin, ymin) corner, radius 2.3 fine units, p = 0.75."""
    x, y = _centres()
    return _paint((np.hypot(x, y) <= 2.3, 0.75))


#: The unseen set, by name.
UNSEEN_MAPS: dict[str, Callable[[], FloatMap]] = {
    "ring": unseen_ring,
    "l_shape": unseen_l_shape,
    "two_small_blobs": unseen_two_small_blobs,
    "small_corner_blob": unseen_small_corner_blob,
}


def check_maps() -> None:
    """Raise when a map's reference region at :data:`DELTA` is not exactly its plateau."""
    for name, make in UNSEEN_MAPS.items():
        truth = make()
        if not np.array_equal(truth >= truth.mean() + DELTA, truth > BASE):
            raise AssertionError(f"{name}: reference region at delta {DELTA} is not the plateau")


if __name__ == "__main__":
    check_maps()
    for name, make in UNSEEN_MAPS.items():
        truth = make()
        print(f"{name}: {int((truth > BASE).sum())} fine cells")
        for row in truth[::-1]:
            print("   " + "".join("#" if v > BASE else "." for v in row))
