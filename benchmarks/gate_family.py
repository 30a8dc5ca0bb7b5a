"""The retrain-aware gate: false alarms on honest retrains and power against regressions, on the
bundled recipe's real retrains and on synthetic families.

Real (``--maps``, default ``benchmarks/data/retrains/maps``: one folder per checkpoint and run
seed, ``<checkpoint>_run<seed>/<test>.report.json``; each run seed's maps on their own, so
run seed 1 repeats the figures on other rollouts): the checkpoints trained on the bundled
recipe's data with training seeds 0-4 (``bundled``, ``act_s0`` .. ``act_s4``, run seed 0) are
the *retrains*, the others (``act_maxx020_s0``...) the *regressions*.

1. the single-checkpoint gate (``gate_against_baseline``) on every ordered pair of retrains:
   how often one honest retrain fails against another;
2. leave-one-out: every family of 3 retrains gates every retrain outside it (false alarms);
3. every family of 3 gates each regression, and each held-out retrain with a planted grown
   blind spot (a 2x2 touching the family's known blind spot, +0.45 failure probability; a
   test double on real outcomes): power;
4. the same for families of 2, 4 and 5.

Synthetic (test doubles): families of 3 and a 4th draw from a random-effect model
(``RetrainModel``) with the parameters fitted to all the real retrains (or, without maps, to a
synthetic spot map), then the same with the model's field range and scale changed and with a
blind spot whose edge moves by a whole row or column at random (not the model's shape):
false alarms, and power against a planted grown 2x2 +0.45.

    nice -n 10 python benchmarks/gate_family.py [--maps DIR] [--draws 300] [--seed 0]
        [--run-seeds 0 1]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from pytest_pbs.core.gate import RunSummary, gate_against_baseline, gate_against_family
from pytest_pbs.core.gate.family import family_known_cells
from pytest_pbs.core.stats.retrain import RetrainModel, fit_family, fit_model, simulate_family

RETRAINS = ("bundled", "act_s0", "act_s1", "act_s2", "act_s3", "act_s4")
ALPHA = 0.05


def load_maps(root: Path, run_seed: int = 0) -> dict[str, RunSummary]:
    """``checkpoint -> RunSummary`` of the maps of one run seed."""
    out = {}
    for folder in sorted(root.glob(f"*_run{run_seed}")):
        reports = sorted(folder.glob("*.report.json"))
        if reports:
            name = folder.name[: -len(f"_run{run_seed}")]
            out[name] = RunSummary.from_report(json.loads(reports[0].read_text()), folder.name)
    return out


def _rate(count: int, total: int) -> str:
    if total == 0:
        return "-"
    p = count / total
    return f"{count}/{total} = {p:.3f} (SE {np.sqrt(max(p * (1 - p), 1e-12) / total):.3f})"


def with_counts(run: RunSummary, failures: np.ndarray, name: str) -> RunSummary:
    """The same run with other failure counts (a test double on real outcomes)."""
    from dataclasses import replace

    return replace(run, failures=failures.astype(np.int64), source=name, outcomes=None)


def grown_cells(family: Sequence[RunSummary]) -> list[tuple[int, int]]:
    """The 2x2 outside the family's known cells that touches them and fails least."""
    known = family_known_cells(family)
    side = family[0].grid
    pooled = sum(r.failures for r in family) / np.maximum(sum(r.n for r in family), 1)
    best: tuple[float, list[tuple[int, int]]] | None = None
    for r, c in itertools.product(range(side - 1), range(side - 1)):
        cells = [(r, c), (r + 1, c), (r, c + 1), (r + 1, c + 1)]
        if set(cells) & known or any(family[0].n[x] == 0 for x in cells):
            continue
        near = any(
            (a + da, b + db) in known
            for a, b in cells
            for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1))
        )
        score = float(sum(pooled[x] for x in cells))
        if near and (best is None or score < best[0]):
            best = (score, cells)
    assert best is not None
    return best[1]


def plant(
    run: RunSummary, cells: Sequence[tuple[int, int]], rise: float, rng: np.random.Generator
) -> RunSummary:
    """Each success in ``cells`` turns into a failure with probability ``rise / (1 - p)``."""
    failures = run.failures.copy()
    for cell in cells:
        n, c = int(run.n[cell]), int(failures[cell])
        p = c / n if n else 0.0
        failures[cell] = c + rng.binomial(n - c, min(1.0, rise / max(1 - p, 1e-9)))
    return with_counts(run, failures, run.source + " + grown 2x2")


def real_part(maps: dict[str, RunSummary], seed: int) -> RetrainModel | None:
    """Sections 1-4 on the real maps; the model fitted to all retrains (for the synthetic part)."""
    retrains = [name for name in RETRAINS if name in maps]
    regressions = [name for name in maps if name not in RETRAINS]
    print(f"retrains: {', '.join(retrains)}; regressions: {', '.join(regressions) or 'none'}")
    if len(retrains) < 3:
        print("fewer than 3 retrains: no real part")
        return None
    single = [
        not gate_against_baseline(maps[b], maps[a], ALPHA).passed
        for a, b in itertools.permutations(retrains, 2)
    ]
    print(f"1. single-checkpoint gate, retrain vs retrain: fails {_rate(sum(single), len(single))}")
    for size in (2, 3, 4, 5):
        if size >= len(retrains):
            continue
        _family_section(maps, retrains, regressions, size, seed)
    runs = [maps[name] for name in retrains]
    n = np.stack([r.n.ravel() for r in runs]).astype(float)
    c = np.stack([r.failures.ravel() for r in runs]).astype(float)
    live = (n > 0).all(axis=0)
    fit = fit_family(n, c, runs[0].grid, live)
    model = fit_model(fit, float(n.mean()), runs[0].grid, live)
    print(
        f"   the model fitted to all {len(runs)} retrains: sigma_a {model.sigma_a:.2f}, tau "
        f"{model.tau:.2f}, ell {model.ell:g} cells; window dispersions "
        + " ".join(f"{d:.2f}" for d in fit.dispersion)
    )
    return model


def _family_section(
    maps: dict[str, RunSummary], retrains: list[str], regressions: list[str], size: int, seed: int
) -> None:
    rng = np.random.default_rng([seed, size])
    alarms, planted, caught = [], [], {name: [] for name in regressions}
    start = time.process_time()
    for family_names in itertools.combinations(retrains, size):
        family = [maps[name] for name in family_names]
        cells = grown_cells(family)
        for held in retrains:
            if held in family_names:
                continue
            alarms.append(not gate_against_family(maps[held], family, ALPHA).passed)
            grown = plant(maps[held], cells, 0.45, rng)
            planted.append(not gate_against_family(grown, family, ALPHA).passed)
        for name in regressions:
            caught[name].append(not gate_against_family(maps[name], family, ALPHA).passed)
    per = (time.process_time() - start) / max(
        len(alarms) + len(planted) + sum(map(len, caught.values())), 1
    )
    print(f"{'2' if size == 2 else size}. family of {size}:")
    print(f"   held-out retrain fails (false alarm): {_rate(sum(alarms), len(alarms))}")
    power = _rate(sum(planted), len(planted))
    print(f"   held-out retrain + planted grown 2x2 +0.45 fails (power): {power}")
    for name, hits in caught.items():
        print(f"   regression {name} fails (power): {_rate(sum(hits), len(hits))}")
    print(f"   CPU {per:.2f} s per gate")


def _summaries(
    n: np.ndarray, c: np.ndarray, side: int, names: str, spot: np.ndarray
) -> list[RunSummary]:
    """Runs of a synthetic family; their scans found the ``spot`` cells (1x1 windows)."""
    windows = [
        {"row": int(i) // side, "col": int(i) % side, "height": 1, "width": 1}
        for i in np.flatnonzero(spot)
    ]
    out = []
    for j in range(n.shape[0]):
        report = {
            "grid": side,
            "workspace": [0, 1, 0, 1],
            "seed": 0,
            "cells": [
                {"row": i // side, "col": i % side, "n": int(n[j, i]), "failures": int(c[j, i])}
                for i in range(side * side)
            ],
            "regions": [],
            "scan": {"permutations": 999, "max_window": 3, "windows": windows},
        }
        out.append(RunSummary.from_report(report, f"{names} {j}"))
    return out


def synthetic_spot_model(side: int = 7) -> RetrainModel:
    """Test double: a 4x4 blind spot at 0.5 with a 0.2 rim on 0.02, the bundled scale."""
    p = np.full((side, side), 0.02)
    p[0:4, 2:7] = 0.2
    p[0:3, 3:6] = 0.5
    return RetrainModel(np.log(p / (1 - p)).ravel(), sigma_a=0.5, tau=0.6, ell=1.0)


def _shift(values: np.ndarray, axis: int, step: int) -> np.ndarray:
    """``values`` moved ``step`` cells along ``axis``, the border cells repeated (no wrap)."""
    if step == 0:
        return values
    padded = np.pad(values, [(1, 1) if a == axis else (0, 0) for a in range(2)], mode="edge")
    start = 1 - step
    index = [slice(start, start + values.shape[a]) if a == axis else slice(None) for a in range(2)]
    return padded[tuple(index)]


def _edge_moves(
    model: RetrainModel, side: int
) -> Callable[[np.random.Generator, np.ndarray], np.ndarray]:
    """Test double outside the model: each checkpoint's map is the recipe's shifted by one row
    or column at random (or not at all), plus its checkpoint shift."""

    def draw(rng: np.random.Generator, n: np.ndarray) -> np.ndarray:
        out = []
        mu = model.mu.reshape(side, side)
        for run in range(n.shape[0]):
            axis, step = int(rng.integers(0, 2)), int(rng.integers(-1, 2))
            shifted = _shift(mu, axis, step)
            logit = shifted.ravel() + model.sigma_a * rng.standard_normal()
            out.append(rng.binomial(n[run].astype(np.int64), 1 / (1 + np.exp(-logit))))
        return np.asarray(out)

    return draw


def synthetic_part(
    model: RetrainModel, layout: np.ndarray, side: int, draws: int, seed: int
) -> None:
    """Families of 3 and a candidate from the model and its variants; ``layout`` is the
    rollouts per cell of every run (the real maps', or 20 everywhere)."""
    from dataclasses import replace

    cases: list[tuple[str, Callable[[np.random.Generator, np.ndarray], np.ndarray]]] = []
    for label, variant in (
        ("the fitted model", model),
        ("independent cells (ell 0)", replace(model, ell=0.0)),
        ("longer range (ell x 2 + 1)", replace(model, ell=2 * model.ell + 1)),
        ("larger scale (tau x 1.5)", replace(model, tau=1.5 * model.tau)),
    ):
        cases.append((label, lambda rng, n, v=variant: simulate_family(v, n, side, 1, rng)[0]))
    cases.append(("edge moves by a row/column", _edge_moves(model, side)))
    n = np.tile(layout.ravel().astype(float), (4, 1))
    spot = (1 / (1 + np.exp(-model.mu)) > 0.25) & (n[0] > 0)
    for label, draw in cases:
        alarms = caught = 0
        start = time.process_time()
        for index in range(draws):
            rng = np.random.default_rng([seed, len(label), index])
            c = draw(rng, n).astype(float)
            runs = _summaries(n, c, side, "synthetic", spot)
            family, candidate = runs[:3], runs[3]
            alarms += not gate_against_family(candidate, family, ALPHA).passed
            grown = plant(candidate, grown_cells(family), 0.45, rng)
            caught += not gate_against_family(grown, family, ALPHA).passed
        cpu = (time.process_time() - start) / (2 * draws)
        print(
            f"   {label:30s} false alarms {_rate(alarms, draws)}; grown 2x2 +0.45 caught "
            f"{_rate(caught, draws)}; CPU {cpu:.2f} s per gate"
        )


def main() -> None:
    """Both parts."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", default="benchmarks/data/retrains/maps")
    parser.add_argument("--draws", type=int, default=300, help="synthetic draws (0: none)")
    parser.add_argument("--run-seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    start, cpu = time.perf_counter(), time.process_time()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; alpha {ALPHA}")
    model, maps = None, {}
    for run_seed in args.run_seeds:
        found = load_maps(Path(args.maps), run_seed) if Path(args.maps).is_dir() else {}
        if found:
            print(f"== the maps of run seed {run_seed}")
            fitted = real_part(found, args.seed)
            if model is None:
                model, maps = fitted, found
    side = next(iter(maps.values())).grid if maps else 7
    layout = maps["bundled"].n if "bundled" in maps else np.full((side, side), 20)
    if args.draws:
        print(f"synthetic families of 3 ({args.draws} draws per case; test doubles):")
        synthetic_part(model or synthetic_spot_model(side), layout, side, args.draws, args.seed)
    print(f"wall {time.perf_counter() - start:.1f} s, CPU {time.process_time() - cpu:.1f} s")


if __name__ == "__main__":
    main()
