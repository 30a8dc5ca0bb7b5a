"""Global Moran's I against esda's ``Moran`` with binary rook weights from libpysal."""

from __future__ import annotations

import math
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


def esda_masked(values: np.ndarray, mask: np.ndarray, permutations: int = 0) -> tuple[float, float]:
    """esda's I (and p_sim) on the included cells only, rook neighbours among them."""
    keep = np.flatnonzero(mask.ravel())
    position = {int(flat): i for i, flat in enumerate(keep)}
    rows, cols = values.shape
    neighbours: dict[int, list[int]] = {}
    for flat, i in position.items():
        r, c = divmod(flat, cols)
        near = [(r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)]
        neighbours[i] = [
            position[rr * cols + cc]
            for rr, cc in near
            if 0 <= rr < rows and 0 <= cc < cols and (rr * cols + cc) in position
        ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        weights = libpysal.weights.W(neighbours)
        result = esda.Moran(
            values.ravel()[keep], weights, transformation="B", permutations=permutations
        )
    return float(result.I), float(result.p_sim) if permutations else float("nan")


@pytest.mark.parametrize("seed", range(5))
def test_masked_cells_leave_the_weights_as_in_esda(seed: int) -> None:
    from pytest_pbs.core.stats.moran import morans_i as masked_i

    rng = np.random.default_rng(seed)
    values = rng.gamma(0.5, 2.0, size=(7, 7))
    mask = rng.random((7, 7)) > 0.25
    values[~mask] = 0.0  # what an empty cell's LLR is: it must not count
    assert masked_i(values, mask) == pytest.approx(esda_masked(values, mask)[0], abs=1e-10)
    # Dropping a cell is not the same as keeping it at 0.
    assert masked_i(values, mask) != pytest.approx(masked_i(values), abs=1e-6)


def test_permutation_p_value_agrees_with_esda_in_distribution() -> None:
    from pytest_pbs.core.stats.moran import moran_test

    rng = np.random.default_rng(7)
    values = rng.gamma(0.5, 2.0, size=(7, 7))
    values[2:4, 2:4] += 3.0  # a clustered blob: positive autocorrelation
    mask = np.ones((7, 7), dtype=bool)
    mask[0, 0] = mask[6, 3] = False
    np.random.seed(11)  # noqa: NPY002  (esda draws from numpy's global generator)
    esda_i_value, esda_p = esda_masked(values, mask, permutations=4999)
    ours = moran_test(values, mask, permutations=4999, rng=np.random.default_rng(3))
    assert ours is not None
    assert ours.i == pytest.approx(esda_i_value, abs=1e-10)
    # Two Monte Carlo estimates of the same tail probability: within a few of their SEs.
    se = math.sqrt(max(esda_p, 1e-3) * (1 - esda_p) / 4999)
    assert abs(ours.p_value - esda_p) <= 5 * se + 2 / 5000


def test_moran_test_is_none_when_undefined() -> None:
    from pytest_pbs.core.stats.moran import moran_test

    rng = np.random.default_rng(0)
    assert moran_test(np.full((3, 3), 2.0), rng=rng) is None
    assert moran_test(np.arange(9.0).reshape(3, 3), permutations=0, rng=rng) is None


def test_one_sided_clustering_p_agrees_with_esdas_simulated_tail() -> None:
    """The named one-sided p against esda's own permuted I's: ``(1 + #{I* >= I}) / (R + 1)``."""
    from pytest_pbs.core.stats.moran import moran_test

    rng = np.random.default_rng(5)
    values = rng.gamma(0.5, 2.0, size=(6, 6))
    values[1:3, 1:3] += 1.0  # mild clustering: the p is in the middle, where the tails differ
    weights = libpysal.weights.lat2W(6, 6, rook=True)
    np.random.seed(2)  # noqa: NPY002  (esda draws from numpy's global generator)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reference = esda.Moran(values.ravel(), weights, transformation="B", permutations=4999)
    esda_one_sided = (1 + int((reference.sim >= reference.I).sum())) / 5000
    ours = moran_test(values, permutations=4999, rng=np.random.default_rng(9))
    assert ours is not None
    se = math.sqrt(esda_one_sided * (1 - esda_one_sided) / 4999)
    assert abs(ours.p_clustering - esda_one_sided) <= 5 * se + 2 / 5000
    # the folded value is the smaller tail: never above the one-sided one
    assert ours.p_value <= ours.p_clustering + 1e-12


def test_one_sided_p_is_large_for_dispersion() -> None:
    from pytest_pbs.core.stats.moran import moran_test

    board = np.indices((6, 6)).sum(axis=0) % 2 * 3.0 + np.arange(36).reshape(6, 6) * 1e-3
    result = moran_test(board, permutations=199, rng=np.random.default_rng(0))
    assert result is not None
    assert result.p_clustering > 0.99  # a checkerboard is the opposite of clustering
    assert result.p_value < 0.01  # while the folded value calls it extreme


@pytest.mark.slow
@pytest.mark.parametrize(("shape", "zero_share"), [((7, 7), 0.0), ((7, 7), 0.6), ((4, 9), 0.3)])
def test_one_sided_p_holds_its_level_under_the_null(
    shape: tuple[int, int], zero_share: float
) -> None:
    """Exchangeable values (many tied zeros, as cell LLRs are): P(p <= 0.05) <= 0.05 + 2 SE."""
    from pytest_pbs.core.stats.moran import moran_test

    rng = np.random.default_rng([11, shape[0], round(zero_share * 10)])
    runs, one_sided, folded = 600, 0, 0
    for _ in range(runs):
        values = rng.gamma(0.5, 2.0, size=shape) * (rng.random(shape) >= zero_share)
        result = moran_test(values, permutations=199, rng=rng)
        if result is None:
            continue
        one_sided += result.p_clustering <= 0.05
        folded += result.p_value <= 0.05
    se = math.sqrt(0.05 * 0.95 / runs)
    assert one_sided / runs <= 0.05 + 2 * se
    assert folded / runs > 0.05 + 2 * se  # why the folded value is not the one printed
