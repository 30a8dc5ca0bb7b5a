"""Honest power: detectable rises checked by simulating the scan, and the verdict labels."""

from __future__ import annotations

import numpy as np
import pytest

from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.stats.power import (
    binomial_pmf,
    detectable_rise,
    detection_probability,
    power_figures,
)
from pytest_pbs.core.stats.selection import scan_counts
from pytest_pbs.core.verdict import Verdict, power_line, verdict_label
from pytest_pbs.core.workspace import Grid, Workspace


@pytest.mark.parametrize("n", [1, 4, 37, 980, 20000])
@pytest.mark.parametrize("q", [0.0, 1e-4, 0.15, 0.5, 0.97, 1.0])
def test_binomial_pmf_matches_scipy(n: int, q: float) -> None:
    from scipy.stats import binom

    values = np.arange(n + 1)
    expected = binom.pmf(values, n, q)
    got = binomial_pmf(values, n, q)
    assert np.allclose(got, expected, rtol=1e-9, atol=1e-300)
    assert got.sum() == pytest.approx(1.0, abs=1e-9)


def test_detection_probability_matches_simulation_of_the_window_llr() -> None:
    from pytest_pbs.core.stats.llr import scan_llr

    rng = np.random.default_rng(0)
    p, delta, n_in, n_out, critical = 0.15, 0.2, 80, 900, 6.0
    c_in = rng.binomial(n_in, p + delta, size=20000)
    c_out = rng.binomial(n_out, p, size=20000)
    simulated = float((scan_llr(c_in, n_in, c_in + c_out, n_in + n_out) > critical).mean())
    exact = detection_probability(delta, p, n_in, n_out, critical)
    assert exact == pytest.approx(simulated, abs=0.015)


def test_a_2x2_blind_spot_at_the_detectable_rise_is_found_about_80_percent() -> None:
    """The figure is for the planted window alone, so the full scan finds it at least as often."""
    counts = np.full((7, 7), 20)
    rng = np.random.default_rng(1)
    critical = scan_counts(
        counts, rng.binomial(counts, 0.15), permutations=999, rng=np.random.default_rng(2)
    ).critical_llr
    rise = detectable_rise(0.15, 80, 900, critical)
    assert rise is not None and 0.1 < rise < 0.3
    found = 0
    runs = 120
    for run in range(runs):
        rates = np.full((7, 7), 0.15)
        rates[2:4, 2:4] += rise
        failures = rng.binomial(counts, rates)
        scan = scan_counts(
            counts, failures, permutations=199, rng=np.random.default_rng([3, run]), max_steps=1
        )
        found += bool(scan.accepted) and scan.selected[2:4, 2:4].any()
    assert found / runs >= 0.7


def test_power_status() -> None:
    counts = np.full((7, 7), 20)
    ok = power_figures(counts, np.full((7, 7), 3), 6.2)
    assert ok is not None and ok.status == "ok" and ok.rise_2x2 is not None
    assert ok.rise_1cell is not None and ok.rise_1cell > ok.rise_2x2
    few = power_figures(np.full((7, 7), 5), np.ones((7, 7), dtype=int), 6.2)
    assert few is not None and few.status == "underpowered" and "2x2" in (few.reason or "")
    # Two rollouts a cell on a 3 x 3 grid: no rise reaches 80% power, and the reason says so
    # (not "needs no rise", which read as if any spot would be seen).
    # (the LIBERO example's 3 x 3, K = 2 run: 6 feasible cells, 2 failures of 12).
    feasible = np.array([[2, 2, 2], [0, 0, 0], [2, 2, 2]])
    hopeless = power_figures(feasible, np.array([[1, 0, 1], [0, 0, 0], [0, 0, 0]]), 6.2)
    assert hopeless is not None and hopeless.rise_2x2 is None
    assert hopeless.status == "underpowered"
    assert "no 2x2 blind spot above FR 0.17, however strong, is seen" in (hopeless.reason or "")
    always = power_figures(counts, counts, 6.2)
    assert always is not None and always.status == "inconclusive"
    assert "failed in 100.0%" in (always.reason or "")
    never = power_figures(counts, np.zeros((7, 7), dtype=int), 6.2)
    assert (
        never is not None and never.status == "inconclusive" and "succeeded" in (never.reason or "")
    )
    assert power_figures(np.zeros((3, 3), dtype=int), np.zeros((3, 3), dtype=int), 6.0) is None


def _records(rate: np.ndarray, k: int, seed: int) -> list[RolloutRecord]:
    rng = np.random.default_rng(seed)
    n = rate.shape[0]
    return [
        RolloutRecord(
            x=(c + rng.random()) / n,
            y=(r + rng.random()) / n,
            failed=bool(rng.random() < rate[r, c]),
        )
        for r in range(n)
        for c in range(n)
        for _ in range(k)
    ]


def test_verdict_labels_in_words() -> None:
    grid = Grid(Workspace(0, 1, 0, 1), 7)
    passed = Verdict(True, ())
    fine = analyze(_records(np.full((7, 7), 0.2), 20, 0), grid, seed=0)
    assert verdict_label(fine, passed) == "PASS"
    assert "for a 2x2 blind spot" in (power_line(fine) or "")
    weak = analyze(_records(np.full((7, 7), 0.2), 3, 0), grid, seed=0)
    assert verdict_label(weak, passed).startswith("PASS (underpowered: ")
    stand_in = analyze(_records(np.ones((7, 7)), 5, 0), grid, seed=0)
    assert verdict_label(stand_in, passed).startswith("INCONCLUSIVE (the policy failed in 100.0%")
    assert verdict_label(stand_in, Verdict(False, ("x",))) == "FAIL"


def test_cells_detection_probability_matches_simulation_of_four_single_cells() -> None:
    """W = 1: a 2x2 spot is seen through its four cells' own LLRs; exact sum vs brute force."""
    from pytest_pbs.core.stats.llr import scan_llr
    from pytest_pbs.core.stats.power import cells_detection_probability

    rng = np.random.default_rng(4)
    p, delta, k, n_out, critical = 0.15, 0.3, 10, 450, 5.5
    inside = rng.binomial(k, p + delta, size=(100_000, 4))
    outside = rng.binomial(n_out, p, size=100_000)
    llr = scan_llr(inside, k, (inside.sum(axis=1) + outside)[:, None], 4 * k + n_out)
    simulated = float((llr.max(axis=1) > critical).mean())
    exact = cells_detection_probability(delta, p, k, 4, n_out, critical)
    assert exact == pytest.approx(simulated, abs=4 * np.sqrt(simulated * (1 - simulated) / 1e5))
    one = cells_detection_probability(delta, p, k, 1, n_out, critical)
    assert one == pytest.approx(detection_probability(delta, p, k, n_out, critical))


def test_single_cell_scan_needs_a_larger_2x2_rise() -> None:
    counts, failures = np.full((7, 7), 10), np.full((7, 7), 2)
    windows = power_figures(counts, failures, 6.0, max_window=2)
    cells = power_figures(counts, failures, 6.0, max_window=1)
    assert windows is not None and cells is not None
    assert windows.rise_2x2 is not None and cells.rise_2x2 is not None
    assert cells.rise_2x2 > windows.rise_2x2 + 0.05
    assert cells.rise_1cell == windows.rise_1cell
    assert cells.reason is not None and "single cells" in cells.reason


@pytest.mark.slow
@pytest.mark.parametrize("max_window", [1, 2, 3])
@pytest.mark.parametrize("spot", [1, 2])
def test_simulated_power_at_the_reported_rise_is_at_least_80_percent(
    max_window: int, spot: int
) -> None:
    """The scan with largest side W, at the reported rise, finds the spot in >= 80% (- 3 SE).

    The figure is exact for the spot's own windows, so the power there is 0.80 or a little
    more (other windows add detections); before, W = 1 reported a 2x2 rise that the scan found
    in about 30% of runs."""
    from pytest_pbs.core.stats.selection import window_llrs

    counts = np.full((7, 7), 10)
    rng = np.random.default_rng([5, max_window, spot])
    flat = rng.binomial(counts, 0.15)
    critical = scan_counts(
        counts, flat, max_window=max_window, permutations=999, rng=rng
    ).critical_llr
    figures = power_figures(counts, flat, critical, max_window)
    assert figures is not None
    rise = figures.rise_1cell if spot == 1 else figures.rise_2x2
    assert rise is not None
    runs, found = 2000, 0
    for _ in range(runs):
        rates = np.full((7, 7), figures.fr)
        row, col = (int(v) for v in rng.integers(0, 7 - spot + 1, 2))
        rates[row : row + spot, col : col + spot] = min(1.0, figures.fr + rise)
        failures = rng.binomial(counts, rates)
        found += window_llrs(counts, failures, max_window)[1].max() > critical
    power = found / runs
    assert power >= 0.8 - 3 * np.sqrt(0.8 * 0.2 / runs)
