"""Blind-spot regions: 4-neighbour connected components of the selected cells."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

_ROOK = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]])


def connected_regions(selected: npt.ArrayLike) -> list[list[tuple[int, int]]]:
    """Split a boolean ``N x N`` selection into edge-connected components.

    Returns
    -------
    list of list of (row, col)
        One list of cells per component, cells in row-major order, components ordered by
        their first cell (row-major).
    """
    mask = np.asarray(selected, dtype=bool)
    from scipy import ndimage  # imported on use, not at plugin load

    labels, count = ndimage.label(mask, structure=_ROOK)
    components: list[list[tuple[int, int]]] = []
    for label in range(1, count + 1):
        rows, cols = np.nonzero(labels == label)
        components.append([(int(r), int(c)) for r, c in zip(rows, cols, strict=True)])
    components.sort(key=lambda cells: cells[0])
    return components
