"""top:M and Kneedle selection, and ``--select`` parsing."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from kneed import KneeLocator

from pytest_pbs.core.stats.selection import SelectionRule, select_kneedle, select_top_m
from pytest_pbs.errors import PbsInputError

# LLR grids with many zeros and many ties, as real cell scores have.
llr_grids = st.integers(1, 6).flatmap(
    lambda side: st.lists(
        st.sampled_from([0.0, 0.0, 0.5, 1.0, 1.0, 2.5, 3.0, 7.25]),
        min_size=side * side,
        max_size=side * side,
    ).map(lambda values: np.array(values).reshape(side, side))
)


def reference_top_m(llr: np.ndarray, m: int) -> set[int]:
    """Brute force: rank flat indices by (-LLR, index), keep the first m with LLR > 0."""
    ranked = sorted(range(llr.size), key=lambda i: (-llr.flat[i], i))
    return {i for i in ranked[:m] if llr.flat[i] > 0}


@settings(max_examples=200, deadline=None)
@given(llr_grids, st.integers(1, 40))
def test_top_m_matches_brute_force_and_skips_zero_cells(llr: np.ndarray, m: int) -> None:
    chosen = select_top_m(llr, m)
    assert chosen.shape == llr.shape
    assert set(np.flatnonzero(chosen).tolist()) == reference_top_m(llr, m)
    assert not (chosen & (llr <= 0)).any()
    assert chosen.sum() <= m


def test_top_m_ties_break_by_row_major_index() -> None:
    llr = np.ones((3, 3))
    assert np.flatnonzero(select_top_m(llr, 4)).tolist() == [0, 1, 2, 3]
    llr = np.array([[0.0, 2.0, 1.0], [2.0, 1.0, 2.0], [0.0, 0.0, 1.0]])
    # Three cells tie at 2.0 (flat 1, 3, 5); top:2 takes the first two of them in row-major order.
    assert np.flatnonzero(select_top_m(llr, 2)).tolist() == [1, 3]


def test_top_m_all_zero_selects_nothing() -> None:
    assert not select_top_m(np.zeros((7, 7)), 7).any()


def kneed_reference(llr: np.ndarray) -> set[int] | None:
    """kneed itself on the positive LLRs sorted descending; None when it finds no knee."""
    flat = llr.ravel()
    order = sorted((i for i in range(flat.size) if flat[i] > 0), key=lambda i: (-flat[i], i))
    if len(order) < 3:
        return None
    x = np.arange(1, len(order) + 1)
    y = np.array([flat[i] for i in order])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        knee = KneeLocator(x, y, curve="convex", direction="decreasing", S=1.0).knee
    return None if knee is None else set(order[: int(knee)])


@settings(max_examples=150, deadline=None)
@given(
    st.integers(3, 7).flatmap(
        lambda side: st.lists(
            st.one_of(st.just(0.0), st.floats(0.01, 30.0)),
            min_size=side * side,
            max_size=side * side,
        ).map(lambda values: np.array(values).reshape(side, side))
    )
)
@pytest.mark.slow
def test_kneedle_matches_kneed(llr: np.ndarray) -> None:
    result = select_kneedle(llr)
    expected = kneed_reference(llr)
    if expected is None:
        assert not result.selected.any()
        assert result.knee is None
        assert result.note
    else:
        assert set(np.flatnonzero(result.selected).tolist()) == expected
        assert result.knee == len(expected)
        assert result.note is None


def test_kneedle_on_an_elbow_picks_the_head() -> None:
    llr = np.zeros((7, 7))
    tail = np.linspace(0.9, 0.1, 20)
    flat = llr.ravel()
    flat[[10, 11, 17, 18]] = [12.0, 11.0, 10.5, 10.0]
    flat[20:40] = tail
    result = select_kneedle(flat.reshape(7, 7))
    assert result.knee is not None
    assert set(np.flatnonzero(result.selected).tolist()) <= {10, 11, 17, 18, 20, 21}
    assert {10, 11, 17, 18} <= set(np.flatnonzero(result.selected).tolist())


def test_kneedle_no_knee_says_so() -> None:
    flat = np.zeros(49)
    flat[:5] = [5.0, 4.0, 3.0, 2.0, 1.0]  # a straight line has no knee
    result = select_kneedle(flat.reshape(7, 7))
    assert result.knee is None and not result.selected.any()
    assert result.note is not None and "knee" in result.note


def test_kneedle_too_few_positive_cells() -> None:
    flat = np.zeros(49)
    flat[[3, 9]] = [4.0, 1.0]
    result = select_kneedle(flat.reshape(7, 7))
    assert not result.selected.any() and result.note is not None and "2 cells" in result.note


@pytest.mark.parametrize(
    ("text", "kind", "m"),
    [
        ("top:7", "top", 7),
        (" TOP:1 ", "top", 1),
        ("kneedle", "kneedle", None),
        ("significant", "significant", None),
    ],
)
def test_parse_valid_rules(text: str, kind: str, m: int | None) -> None:
    rule = SelectionRule.parse(text)
    assert (rule.kind, rule.m) == (kind, m)
    assert SelectionRule.parse(str(rule)) == rule


@pytest.mark.parametrize("text", ["top:0", "top:", "top:-1", "top:x", "best", "", "top 3"])
def test_parse_invalid_rules_name_the_source(text: str) -> None:
    with pytest.raises(PbsInputError, match="from --select") as info:
        SelectionRule.parse(text, where="--select")
    assert "top:M" in str(info.value)


def test_subset_and_margin_rules_parse_and_print() -> None:
    from pytest_pbs.core.stats.selection import SelectionRule

    assert SelectionRule.parse("subset") == SelectionRule("subset")
    rule = SelectionRule.parse("margin:0.15")
    assert rule.kind == "margin" and rule.delta == 0.15 and str(rule) == "margin:0.15"
    for bad in ("margin:0", "margin:1.5", "margin:", "subset:3"):
        with pytest.raises(PbsInputError, match="margin:D"):
            SelectionRule.parse(bad)
