"""Early decision against a baseline (``--pbs-early-stop`` with ``--pbs-baseline``): false
alarms under optional stopping, power, and the budget used.

Synthetic (test doubles: paired Bernoulli runs on a 7x7 grid, K = 20, 10 stages, base 0.15
with a known 2x2 at 0.55; the candidate reuses the baseline's outcome noise with probability
``c``): the same policy (c = 1, 0.9, 0.5, and cell rates varying without pattern), a grown
2x2 +0.45 next to the known spot, a new 2x2 +0.45 away from it, the design regression (2x2
+0.3: passed early at most beta = 0.04 of the time), worse everywhere +0.15.

Bundled policy (``--logs``, default ``benchmarks/data/retrains/maps``): the committed rollout
logs of the bundled checkpoint and its retrains (run seed 0), replayed stage by stage exactly
as the plugin stages them (stage ``j`` = every cell's rollouts ``k_{j-1} <= k < k_j``, paired
with the baseline's rollout of the same seed): the unchanged checkpoint (the bundled one
against its own map), the bundled map with a planted grown 2x2 (+0.45 failure probability on
the rollouts of a 2x2 next to its blind spot; a test double on real outcomes, 200 plantings),
and each retrain and regression checkpoint against the bundled one.

    nice -n 10 python benchmarks/early_stop_baseline.py [--runs 1000] [--seed 0] [--logs DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pytest_pbs.core.stats.baseline_sequential import BaselineDesign, StagePairs, baseline_looks
from pytest_pbs.core.stats.sequential import Look

N, K, STAGES = 7, 20, 10
DESIGN = BaselineDesign(stages=STAGES, k=K)


def _field() -> np.ndarray:
    field = np.full((N, N), 0.15)
    field[1:3, 1:3] = 0.55
    return field


def _with(rows: slice, cols: slice, rate: float) -> Callable[[np.random.Generator], np.ndarray]:
    def draw(rng: np.random.Generator) -> np.ndarray:
        field = _field()
        field[rows, cols] = rate
        return field

    return draw


def synthetic_stages(
    before: np.ndarray, after: np.ndarray, coupling: float, rng: np.random.Generator
) -> list[StagePairs]:
    """Test double: one paired run, cut into the design's stages."""
    noise = rng.random((N, N, K))
    fresh = rng.random((N, N, K))
    cand = np.where(rng.random((N, N, K)) < coupling, noise, fresh) < after[:, :, None]
    base = noise < before[:, :, None]
    return [
        StagePairs(
            (cand[:, :, a:b] & ~base[:, :, a:b]).sum(2),
            (~cand[:, :, a:b] & base[:, :, a:b]).sum(2),
            (~base[:, :, a:b]).sum(2),
            N * N * (b - a),
        )
        for a, b in DESIGN.bounds
    ]


def _rate(count: int, total: int) -> str:
    p = count / total if total else 0.0
    return f"{p:.3f}±{np.sqrt(max(p * (1 - p), 1e-12) / max(total, 1)):.3f}"


def _line(name: str, target: str, looks: list[Look], budget: int) -> None:
    fails = sum(look.decision == "fail" for look in looks)
    early_pass = sum(look.decision == "pass" and look.stage < STAGES for look in looks)
    share = np.array([look.n_rollouts / budget for look in looks])
    print(
        f"{name:36s} {target:18s} fails {_rate(fails, len(looks))}  passes early "
        f"{_rate(early_pass, len(looks))}  budget used mean {share.mean():.2f} median "
        f"{np.median(share):.2f} (fail: {_median(share, looks, 'fail')}, pass: "
        f"{_median(share, looks, 'pass')})"
    )


def _median(share: np.ndarray, looks: list[Look], decision: str) -> str:
    chosen = [s for s, look in zip(share, looks, strict=True) if look.decision == decision]
    return f"{np.median(chosen):.2f}" if chosen else "-"


def synthetic_part(runs: int, seed: int) -> None:
    """The synthetic cases."""
    same = lambda rng: _field()  # noqa: E731
    cases = [
        ("same policy, c = 1", "fails <= alpha", same, 1.0),
        ("same policy, c = 0.9", "fails <= alpha", same, 0.9),
        ("same policy, c = 0.5", "fails <= alpha", same, 0.5),
        ("cell rates vary, no pattern, c = 0.5", "fails <= alpha", None, 0.5),
        ("grown 2x2 +0.45, c = 1", "fails, <= 50%", _with(slice(1, 3), slice(3, 5), 0.60), 1.0),
        ("grown 2x2 +0.45, c = 0.5", "(power)", _with(slice(1, 3), slice(3, 5), 0.60), 0.5),
        ("new 2x2 +0.45, c = 1", "(power)", _with(slice(4, 6), slice(4, 6), 0.60), 1.0),
        ("design 2x2 +0.3, c = 1", "passes early <= b", _with(slice(4, 6), slice(4, 6), 0.45), 1.0),
        ("worse everywhere +0.15, c = 1", "(power)", lambda rng: _field() + 0.15, 1.0),
    ]
    for index, (name, target, after, coupling) in enumerate(cases):
        looks = []
        start = time.process_time()
        for run in range(runs):
            rng = np.random.default_rng([seed, index, run])
            before = _field() if after is not None else rng.beta(1.5, 8.0, size=(N, N))
            field = after(rng) if after is not None else before
            stages = synthetic_stages(before, field, coupling, rng)
            looks.append(baseline_looks(stages, DESIGN, seed=run)[-1])
        _line(name, target, looks, N * N * K)
        print(f"{'':36s} CPU {(time.process_time() - start) / runs * 1000:.0f} ms per run")


def read_log(path: Path) -> dict[tuple[int, int, int], tuple[int, bool]]:
    """``(row, col, k) -> (rollout seed, failed)`` of a rollout log (errors left out)."""
    out = {}
    for line in path.read_text().splitlines()[1:]:
        record = json.loads(line)
        if record.get("error") is None and record.get("cell") is not None:
            row, col = record["cell"]
            out[(int(row), int(col), int(record["k"]))] = (
                int(record["seed"]),
                bool(record["failed"]),
            )
    return out


def replay(base: dict, cand: dict, side: int) -> list[StagePairs]:
    """The candidate's log cut into stages, each rollout paired with the baseline's."""
    by_seed = {(r, c, seed): failed for (r, c, _), (seed, failed) in base.items()}
    stages = []
    for a, b in DESIGN.bounds:
        worse, better, successes = (np.zeros((side, side), dtype=np.int64) for _ in range(3))
        rollouts = 0
        for (r, c, k), (seed, failed) in cand.items():
            if not a <= k < b or (r, c, seed) not in by_seed:
                continue
            before = by_seed[(r, c, seed)]
            rollouts += 1
            worse[r, c] += failed and not before
            better[r, c] += before and not failed
            successes[r, c] += not before
        stages.append(StagePairs(worse, better, successes, rollouts))
    return stages


def planted(log: dict, cells: list[tuple[int, int]], rise: float, rng: np.random.Generator) -> dict:
    """Each success of a rollout in ``cells`` turns into a failure with probability ``rise``."""
    return {
        key: (seed, failed or ((key[0], key[1]) in cells and rng.random() < rise))
        for key, (seed, failed) in log.items()
    }


def bundled_part(root: Path, seed: int) -> None:
    """The bundled policy's logs."""
    logs = {
        folder.name[: -len("_run0")]: read_log(next(folder.glob("*.rollouts.jsonl")))
        for folder in sorted(root.glob("*_run0"))
        if any(folder.glob("*.rollouts.jsonl"))
    }
    if "bundled" not in logs:
        print(f"no bundled rollout log under {root}: no bundled part")
        return
    base = logs["bundled"]
    budget = len(base)
    print(f"bundled policy, {budget} rollouts at full budget, {STAGES} stages:")
    _line(
        "unchanged (bundled vs its own map)",
        "passes, <= 50%",
        [baseline_looks(replay(base, base, N), DESIGN, seed)[-1]],
        budget,
    )
    cells = [(4, 5), (4, 6), (5, 5), (5, 6)]  # next to the known (3, 5), (3, 6); 0/20 there
    looks = []
    for index in range(200):
        rng = np.random.default_rng([seed, 99, index])
        looks.append(
            baseline_looks(replay(base, planted(base, cells, 0.45, rng), N), DESIGN, index)[-1]
        )
    _line("bundled + planted grown 2x2 +0.45", "fails, <= 50%", looks, budget)
    for name, log in logs.items():
        if name != "bundled":
            looks = [baseline_looks(replay(base, log, N), DESIGN, seed)[-1]]
            _line(f"{name} vs bundled", "(retrain or regression)", looks, budget)


def main() -> None:
    """Both parts."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--logs", default="benchmarks/data/retrains/maps")
    args = parser.parse_args()
    start, cpu = time.perf_counter(), time.process_time()
    print(
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; alpha "
        f"{DESIGN.alpha}, beta {DESIGN.beta}, R = {DESIGN.permutations}, {STAGES} stages of K = {K}"
    )
    print(f"synthetic ({args.runs} runs per case; test doubles):")
    synthetic_part(args.runs, args.seed)
    if Path(args.logs).is_dir():
        bundled_part(Path(args.logs), args.seed)
    print(f"wall {time.perf_counter() - start:.1f} s, CPU {time.process_time() - cpu:.1f} s")


if __name__ == "__main__":
    main()
