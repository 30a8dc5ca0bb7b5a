"""The retrain model and the family gate, on synthetic families (test doubles: a truth map with
per-checkpoint random effects drawn from the model itself)."""

from __future__ import annotations

import numpy as np
import pytest

from pytest_pbs.core.gate import RunSummary
from pytest_pbs.core.gate.family import family_known_cells, gate_against_family
from pytest_pbs.core.stats.retrain import (
    RetrainModel,
    checkpoint_effects,
    fit_family,
    fit_model,
    simulate_family,
    window_sums,
)
from pytest_pbs.errors import PbsInputError

SIDE = 7


def synthetic_truth() -> np.ndarray:
    """Logit map: base 0.03, a 3 x 3 blind spot at 0.5 with a 0.2 rim."""
    p = np.full((SIDE, SIDE), 0.03)
    p[0:4, 2:6] = 0.2
    p[0:3, 3:6] = 0.5
    return np.log(p / (1 - p)).ravel()


def synthetic_family(model: RetrainModel, runs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    n = np.full((runs, SIDE * SIDE), 20.0)
    return n, simulate_family(model, n, SIDE, 1, np.random.default_rng(seed))[0].astype(float)


def _summary(n: np.ndarray, c: np.ndarray, name: str, windows=()) -> RunSummary:
    report = {
        "grid": SIDE,
        "workspace": [0, 1, 0, 1],
        "seed": 0,
        "cells": [
            {"row": i // SIDE, "col": i % SIDE, "n": int(n[i]), "failures": int(c[i])}
            for i in range(SIDE * SIDE)
        ],
        "regions": [],
        "scan": {
            "permutations": 999,
            "max_window": 3,
            "windows": [{"row": r, "col": c0, "height": h, "width": w} for r, c0, h, w in windows],
        },
    }
    return RunSummary.from_report(report, name)


def test_window_sums_are_the_brute_force_sums() -> None:
    values = np.random.default_rng(0).random((2, SIDE * SIDE))
    grid = values.reshape(2, SIDE, SIDE)
    sums = window_sums(values, SIDE, 2, 3).reshape(2, SIDE - 1, SIDE - 2)
    assert sums[1, 2, 4] == pytest.approx(grid[1, 2:4, 4:7].sum())


def test_checkpoint_effects_match_each_maps_failures() -> None:
    mu = synthetic_truth()
    n = np.full((3, SIDE * SIDE), 20.0)
    c = np.random.default_rng(1).binomial(20, 0.2, size=(3, SIDE * SIDE)).astype(float)
    a = checkpoint_effects(n, c, mu)
    p = 1 / (1 + np.exp(-(mu[None] + a[:, None])))
    assert (n * p).sum(axis=1) == pytest.approx(c.sum(axis=1), rel=1e-6)


def test_the_fit_recovers_the_model_from_many_checkpoints() -> None:
    truth = RetrainModel(synthetic_truth(), sigma_a=0.4, tau=0.6, ell=1.5)
    n, c = synthetic_family(truth, 40, seed=2)
    live = np.ones(SIDE * SIDE, dtype=bool)
    model = fit_model(fit_family(n, c, SIDE, live), 20.0, SIDE, live)
    assert 0.2 <= model.sigma_a <= 0.8  # the checkpoint shift plus the field's mean
    assert model.tau == pytest.approx(0.6, abs=0.25)
    assert 0.5 <= model.ell <= 3.0
    flat = RetrainModel(synthetic_truth(), sigma_a=0.0, tau=0.0, ell=0.0)
    n, c = synthetic_family(flat, 40, seed=3)
    fitted = fit_family(n, c, SIDE, live)
    assert np.all(fitted.dispersion < 1.4)  # rollout noise only: dispersion near 1


def test_a_family_needs_two_checkpoints() -> None:
    n = np.full(SIDE * SIDE, 20.0)
    run = _summary(n, np.zeros(SIDE * SIDE), "a")
    with pytest.raises(PbsInputError, match="at least 2 runs"):
        gate_against_family(run, [run])


def test_known_cells_are_those_half_the_family_found() -> None:
    n, c = np.full(SIDE * SIDE, 20.0), np.zeros(SIDE * SIDE)
    family = [
        _summary(n, c, "a", [(0, 0, 1, 2)]),
        _summary(n, c, "b", [(0, 1, 1, 2)]),
        _summary(n, c, "c", [(5, 5, 1, 1)]),
    ]
    assert family_known_cells(family) == {(0, 1)}


@pytest.mark.slow
def test_one_more_retrain_passes_and_a_grown_blind_spot_fails() -> None:
    truth = RetrainModel(synthetic_truth(), sigma_a=0.4, tau=0.6, ell=1.5)
    alarms = caught = 0
    draws = 40
    for index in range(draws):
        n, c = synthetic_family(truth, 4, seed=100 + index)
        family = [_summary(n[j], c[j], f"retrain {j}") for j in range(3)]
        alarms += not gate_against_family(_summary(n[3], c[3], "candidate"), family).passed
        grown = c[3].reshape(SIDE, SIDE).copy()
        rng = np.random.default_rng(index)
        grown[3:5, 5:7] = np.maximum(grown[3:5, 5:7], rng.binomial(20, 0.6, size=(2, 2)))
        caught += not gate_against_family(_summary(n[3], grown.ravel(), "grown"), family).passed
    assert alarms / draws <= 0.05 + 2 * np.sqrt(0.05 * 0.95 / draws)
    assert caught / draws >= 0.7
