"""Global Moran's I against esda's ``Moran`` with binary rook weights from libpysal."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pytest_pbs.core.stats.moran import morans_i

esda = pytest.importorskip("esda")
libpysal = pytest.importorskip("libpysal")


def esda_i(values: np.ndarray) -> float:
    """esda's I with ``lat2W(rows, cols, rook=True)`` and binary weights (row-major ids).

    esda 2.x spells the weights transform ``transformation="B"``.
    """
    rows, cols = values.shape
    weights = libpysal.weights.lat2W(rows, cols, rook=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(esda.Moran(values.ravel(), weights, transformation="B", permutations=0).I)


@pytest.mark.parametrize("shape", [(2, 2), (3, 3), (7, 7), (4, 6), (6, 4), (1, 5), (9, 9)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_esda(shape: tuple[int, int], seed: int) -> None:
    rng = np.random.default_rng(seed)
    values = rng.gamma(0.5, 2.0, size=shape) * (rng.random(shape) < 0.6)
    if values.std() == 0:
        values.flat[0] += 1.0
    assert morans_i(values) == pytest.approx(esda_i(values), abs=1e-10)


def test_matches_esda_on_a_spatially_smooth_field() -> None:
    # A non-symmetric gradient: a transposed ordering (column-major) would change the answer
    # only through symmetry, so also check a field with a single off-diagonal hot cell block.
    values = np.zeros((7, 7))
    values[1:3, 4:7] = [[5.0, 3.0, 1.0], [4.0, 2.0, 0.5]]
    values[6, 0] = 2.0
    ours = morans_i(values)
    assert ours is not None and ours > 0
    assert ours == pytest.approx(esda_i(values), abs=1e-10)


def test_checkerboard_is_minus_one() -> None:
    board = np.indices((4, 4)).sum(axis=0) % 2 * 3.0
    assert morans_i(board) == pytest.approx(-1.0, abs=1e-12)


grids = st.tuples(st.integers(2, 7), st.integers(2, 7)).flatmap(
    lambda shape: arrays(np.float64, shape, elements=st.floats(0, 50, width=32))
)


@settings(max_examples=150, deadline=None)
@given(grids)
def test_symmetric_under_transposition_and_reflection(values: np.ndarray) -> None:
    base = morans_i(values)
    variants = [values.T, values[::-1, :], values[:, ::-1], np.rot90(values)]
    for variant in variants:
        other = morans_i(np.ascontiguousarray(variant))
        if base is None:
            assert other is None
        else:
            assert other == pytest.approx(base, abs=1e-9)
            assert -1.0 - 1e-9 <= base <= 1.0 + 1e-9 or values.size < 9


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 8), st.integers(1, 8), st.floats(-1e3, 1e3))
def test_constant_input_is_none(rows: int, cols: int, value: float) -> None:
    assert morans_i(np.full((rows, cols), value)) is None


def test_constant_after_rounding_and_single_cell_are_none() -> None:
    assert morans_i(np.full((7, 7), 0.1)) is None
    assert morans_i(np.array([[3.0]])) is None


def test_rejects_non_grid_input() -> None:
    with pytest.raises(ValueError, match="2-D"):
        morans_i(np.arange(5.0))
