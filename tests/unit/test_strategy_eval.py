"""The Monte-Carlo engine against an independent loop implementation, and its input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pytest_pbs.core.search import get_strategy
from pytest_pbs.core.strategy_eval import (
    load_truth,
    paired_difference,
    reference_region,
    simulate,
    simulate_search,
    validate_truth,
)
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError

GRID = Grid(Workspace(-0.3, 0.3, -0.2, 0.2), 7)


def synthetic_truth() -> np.ndarray:
    """Test double: 14 x 14 truth map, base 0.15, a 0.7 plateau off the cell lines."""
    truth = np.full((14, 14), 0.15)
    truth[7:11, 3:6] = 0.7
    truth[11, 4] = 0.7
    return truth


# --- An independent transcription of docs/method.md §3-4, one rollout at a time. ----------


def _log_l(k: int, n: int, q: float) -> float:
    total = 0.0
    if k:
        total += k * math.log(q)
    if n - k:
        total += (n - k) * math.log(1 - q)
    return total


def _llr(c_in: int, n_in: int, c_out: int, n_out: int) -> float:
    if n_in == 0 or n_out == 0 or not c_in / n_in > c_out / n_out:
        return 0.0
    p = (c_in + c_out) / (n_in + n_out)
    return (
        _log_l(c_in, n_in, c_in / n_in)
        + _log_l(c_out, n_out, c_out / n_out)
        - _log_l(c_in + c_out, n_in + n_out, p)
    )


def _loop_search(truth: np.ndarray, strategy: str, n: int, budget: int, rng) -> float:
    """One search with plain loops; returns F1 of top-7 against {p >= mean + 0.2}."""
    h, w = truth.shape
    fails = [[0] * n for _ in range(n)]
    runs = [[0] * n for _ in range(n)]

    def rollout(x: float, y: float) -> None:  # x, y in [0, 1) workspace units
        row, col = min(int(y * n), n - 1), min(int(x * n), n - 1)
        p = truth[min(int(y * h), h - 1), min(int(x * w), w - 1)]
        runs[row][col] += 1
        fails[row][col] += rng.random() < p

    def in_cell(row: int, col: int) -> None:
        rollout((col + rng.random()) / n, (row + rng.random()) / n)

    def scores() -> list[tuple[float, int]]:
        total_c = sum(map(sum, fails))
        total_n = sum(map(sum, runs))
        out = []
        for i in range(n * n):
            r, c = divmod(i, n)
            out.append(
                (_llr(fails[r][c], runs[r][c], total_c - fails[r][c], total_n - runs[r][c]), i)
            )
        return sorted(out, key=lambda t: (-t[0], t[1]))

    if strategy == "uniform":
        for r in range(n):
            for c in range(n):
                for _ in range(budget // (n * n)):
                    in_cell(r, c)
    elif strategy == "random":
        for _ in range(budget):
            rollout(rng.random(), rng.random())
    else:  # adaptive: 5 per cell, the rest over the top 10 by LLR
        for r in range(n):
            for c in range(n):
                for _ in range(5):
                    in_cell(r, c)
        top = [i for _, i in scores()[:10]]
        rest = budget - 5 * n * n
        for rank, i in enumerate(top):
            for _ in range(rest // 10 + (rank < rest % 10)):
                in_cell(*divmod(i, n))
    chosen = {i for s, i in scores()[:7] if s > 0}
    threshold = truth.mean() + 0.2
    tp = fp = fn = 0
    for i in range(h):
        for j in range(w):
            predicted = (int((i + 0.5) / h * n) * n + int((j + 0.5) / w * n)) in chosen
            actual = truth[i, j] >= threshold
            tp += predicted and actual
            fp += predicted and not actual
            fn += actual and not predicted
    return 2 * tp / (2 * tp + fp + fn)


@pytest.mark.parametrize("strategy", ["uniform", "random", "adaptive"])
def test_simulate_reproduces_the_papers_strategies(strategy: str) -> None:
    truth = synthetic_truth()
    repeats, budget = 150, 490
    rng = np.random.default_rng(2024)
    loop = np.array([_loop_search(truth, strategy, 7, budget, rng) for _ in range(repeats)])
    ours = simulate(
        truth,
        get_strategy(strategy),
        GRID,
        budget=budget,
        delta=0.2,
        repeats=repeats,
        seed=7,
        select="top:7",
    ).f1
    error = math.sqrt(loop.var() / repeats + ours.var() / repeats)
    assert abs(loop.mean() - ours.mean()) < 4 * error + 1e-9, (loop.mean(), ours.mean(), error)


def test_rollouts_follow_the_truth_cell_convention() -> None:
    # Left half fails always, right half never: the failures show where positions landed.
    truth = np.zeros((4, 4))
    truth[:, :2] = 1.0
    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 2)
    counts, failures = simulate_search(truth, get_strategy("uniform"), grid, 400, seed=0, repeat=0)
    assert counts.tolist() == [[100, 100], [100, 100]]
    assert failures.tolist() == [[100, 0], [100, 0]]


def test_row_zero_is_the_smallest_y() -> None:
    truth = np.zeros((2, 2))
    truth[0, :] = 1.0  # bottom row of the workspace fails
    grid = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 2)
    _, failures = simulate_search(truth, get_strategy("uniform"), grid, 40, seed=0, repeat=0)
    assert failures[0].sum() == 20 and failures[1].sum() == 0


@pytest.mark.slow
def test_same_seed_same_result_and_repeats_are_prefix_stable() -> None:
    kwargs = dict(budget=490, delta=0.2, seed=3)
    a = simulate(synthetic_truth(), get_strategy("sequential"), GRID, repeats=6, **kwargs)
    b = simulate(synthetic_truth(), get_strategy("sequential"), GRID, repeats=6, **kwargs)
    c = simulate(synthetic_truth(), get_strategy("sequential"), GRID, repeats=3, **kwargs)
    assert (a.f1 == b.f1).all()
    assert (a.f1[:3] == c.f1).all()


def test_summary_and_json() -> None:
    result = simulate(
        synthetic_truth(), get_strategy("uniform"), GRID, budget=490, delta=0.2, repeats=5
    )
    summary = result.summary()
    assert set(summary) == {"precision", "recall", "f1", "iou"}
    assert summary["f1"]["mean"] == pytest.approx(result.f1.mean())
    assert summary["f1"]["std"] == pytest.approx(result.f1.std())
    assert len(result.to_json()["per_repeat"]["f1"]) == 5


def test_standard_errors_and_common_random_numbers() -> None:
    truth = synthetic_truth()
    a = simulate(truth, get_strategy("uniform"), GRID, budget=980, delta=0.2, repeats=40)
    b = simulate(truth, get_strategy("uniform"), GRID, budget=1029, delta=0.2, repeats=40)
    se = a.summary()["f1"]["se"]
    assert se == pytest.approx(a.f1.std(ddof=1) / np.sqrt(40))
    # 20 of the 21 rollouts per cell are the same draws in both: the paired difference has a
    # far smaller error than two independent means would.
    diff = paired_difference(b.f1, a.f1)
    assert diff["se"] < 0.5 * np.hypot(se, b.summary()["f1"]["se"])


def test_significant_uses_the_given_scan_settings() -> None:
    truth = synthetic_truth()
    loose = simulate(
        truth,
        get_strategy("uniform"),
        GRID,
        budget=490,
        delta=0.2,
        repeats=4,
        select="significant",
        alpha=0.5,
        permutations=19,
    )
    strict = simulate(
        truth,
        get_strategy("uniform"),
        GRID,
        budget=490,
        delta=0.2,
        repeats=4,
        select="significant",
        alpha=0.05,
        permutations=19,
        max_window=1,
    )
    assert loose.selected_cells.sum() >= strict.selected_cells.sum()


@pytest.mark.parametrize(
    ("values", "match"),
    [
        (np.zeros(5), "2-D"),
        (np.zeros((2, 2, 2)), "2-D"),
        (np.zeros((0, 3)), "empty"),
        (np.array([[0.1, np.nan]]), "NaN"),
        (np.array([[0.1, 1.5]]), "\\[0, 1\\]"),
        (np.array([[-0.1, 0.5]]), "\\[0, 1\\]"),
        (np.array([["a", "b"]]), "numeric"),
    ],
)
def test_bad_truth_maps_are_rejected(values: np.ndarray, match: str) -> None:
    with pytest.raises(PbsInputError, match=match):
        validate_truth(values)


def test_load_truth_errors(tmp_path) -> None:
    with pytest.raises(PbsInputError, match="not found"):
        load_truth(tmp_path / "missing.npy")
    bad = tmp_path / "bad.npy"
    bad.write_text("not an array")
    with pytest.raises(PbsInputError, match="not a readable"):
        load_truth(bad)
    good = tmp_path / "good.npy"
    np.save(good, synthetic_truth())
    assert load_truth(good).shape == (14, 14)


def test_reference_region() -> None:
    truth = synthetic_truth()
    assert (reference_region(truth, 0.2) == (truth > 0.5)).all()
    with pytest.raises(PbsInputError, match="empty"):
        reference_region(truth, 0.9)


def test_bad_budget_and_repeats() -> None:
    with pytest.raises(PbsInputError, match="at least N\\^2"):
        simulate(synthetic_truth(), get_strategy("uniform"), GRID, budget=10, delta=0.2, repeats=1)
    with pytest.raises(PbsInputError, match="repeats"):
        simulate(synthetic_truth(), get_strategy("uniform"), GRID, budget=98, delta=0.2, repeats=0)
