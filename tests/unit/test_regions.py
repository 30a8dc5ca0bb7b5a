"""Connected regions (4-neighbour) against a plain breadth-first search."""

from __future__ import annotations

from collections import deque

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pytest_pbs.core.stats.regions import connected_regions


def bfs_components(mask: np.ndarray) -> list[list[tuple[int, int]]]:
    """Edge-connected components by BFS; cells row-major, components by first cell."""
    rows, cols = mask.shape
    seen = np.zeros_like(mask, dtype=bool)
    components = []
    for r in range(rows):
        for c in range(cols):
            if not mask[r, c] or seen[r, c]:
                continue
            queue, found = deque([(r, c)]), []
            seen[r, c] = True
            while queue:
                cr, cc = queue.popleft()
                found.append((cr, cc))
                for nr, nc in ((cr - 1, cc), (cr + 1, cc), (cr, cc - 1), (cr, cc + 1)):
                    if 0 <= nr < rows and 0 <= nc < cols and mask[nr, nc] and not seen[nr, nc]:
                        seen[nr, nc] = True
                        queue.append((nr, nc))
            components.append(sorted(found))
    return components


masks = st.tuples(st.integers(1, 9), st.integers(1, 9)).flatmap(
    lambda shape: arrays(np.bool_, shape)
)


@settings(max_examples=300, deadline=None)
@given(masks)
def test_matches_bfs(mask: np.ndarray) -> None:
    assert connected_regions(mask) == bfs_components(mask)


def test_diagonal_neighbours_are_separate_regions() -> None:
    mask = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=bool)
    assert connected_regions(mask) == [[(0, 0)], [(1, 1)], [(2, 2)]]


def test_u_shape_is_one_region_and_empty_is_none() -> None:
    mask = np.array([[1, 0, 1], [1, 0, 1], [1, 1, 1]], dtype=bool)
    assert connected_regions(mask) == [[(0, 0), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1), (2, 2)]]
    assert connected_regions(np.zeros((4, 4), dtype=bool)) == []
