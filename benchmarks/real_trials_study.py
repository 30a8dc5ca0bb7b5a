"""Real trials on a stand-in robot: coverage, width and trials saved by PPI, measured.

The "real" robot is the tabletop scene under a domain shift (``domain_shift="robot"``,
``"robot-texture"`` or ``"robot-strong"``: camera offset, control noise, table texture,
light), whose own exhaustive map is the truth. Every map is a run of the bundled example at the
same run seed (7 x 7, K = 20), so every simulated rollout has a "real" twin at the same
position and seed. The four maps are kept in ``benchmarks/data/real_standin/<name>/``; they
were made with::

    pytest examples/test_bundled_policy.py -n 2 --pbs-batch=16 --pbs-report=pbs-report/example
    pytest examples/test_bundled_policy.py -n 2 --pbs-batch=16 --pbs-domain-shift=robot \\
        --pbs-report=pbs-report/robot          # and so for robot-texture, robot-strong

Two subcommands:

``study``
    A simulation study that reuses those two maps for many simulated studies. Each cell's
    twenty (simulated, real) pairs are the truth of that cell. One simulated study redraws the
    simulated map from them (a bootstrap of each cell's pairs), draws the real trials of one
    stratum (the report's blind spot, or the rest of the table) as ``pytest-pbs trials`` does,
    reveals their real outcomes and estimates the stratum's real failure rate three ways: PPI
    (power-tuned, CLT interval, what ``pytest-pbs real`` reports), plain PPI with its
    finite-sample interval, and the real trials alone (Agresti-Coull). The truth is the mean
    real rate of the stratum's cells. Scenarios: ``paired`` (the pairs as they are: seeds
    reproduced, as on the stand-in), ``cell`` (the real outcome drawn apart from its partner
    within its cell: a robot that cannot reproduce the seed) and ``disagree`` (besides, the
    cells' real rates shuffled within the stratum: the simulator says nothing about reality).
    Printed per scenario, stratum and number of real trials: the partner correlation, the
    coverage of each interval (with its Monte Carlo standard error), mean widths, and the real
    trials a real-only interval needs for PPI's width (the saving).

``run-sheet``
    Runs a trial sheet's trials on the stand-in with the bundled policy and fills its CSV, so
    that ``pytest-pbs real`` can be tried end to end without a robot.

Usage::

    nice -n 10 python benchmarks/real_trials_study.py study --repeats 2000 \\
        --json benchmarks/data/real_trials_study.json > benchmarks/data/real_trials_study_output.txt
    nice -n 10 python benchmarks/real_trials_study.py run-sheet pbs-report/example/trials \\
        --shift robot
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "benchmarks" / "data" / "real_standin"
sys.path.insert(0, str(REPO))

from pytest_pbs.core.stats import sim2real  # noqa: E402

SCENARIOS = ("paired", "cell", "disagree")
STRATA = ("region", "outside")


@dataclass
class CellPairs:
    """The (simulated, real) outcome pairs of one cell."""

    cell: tuple[int, int]
    sim: np.ndarray
    real: np.ndarray


def _log(folder: Path) -> dict[tuple[tuple[int, int], int], dict]:
    (path,) = sorted(folder.glob("*.rollouts.jsonl"))
    lines = [json.loads(line) for line in path.read_text().splitlines()[1:] if line.strip()]
    return {(tuple(r["cell"]), int(r["k"])): r for r in lines if not r.get("error")}


def load_pairs(sim_dir: Path, real_dir: Path) -> tuple[list[CellPairs], set[tuple[int, int]]]:
    """Each cell's pairs (same position and seed in both runs) and the sim report's region."""
    sim, real = _log(sim_dir), _log(real_dir)
    keys = sorted(set(sim) & set(real))
    for key in keys:
        if sim[key]["seed"] != real[key]["seed"] or sim[key]["x"] != real[key]["x"]:
            raise SystemExit(f"{key}: the two runs differ in position or seed: not twins")
    by_cell: dict[tuple[int, int], list[tuple[float, float]]] = {}
    for key in keys:
        by_cell.setdefault(key[0], []).append((sim[key]["failed"], real[key]["failed"]))
    cells = [
        CellPairs(c, np.array([p[0] for p in v], float), np.array([p[1] for p in v], float))
        for c, v in sorted(by_cell.items())
    ]
    (report_path,) = sorted(sim_dir.glob("*.report.json"))
    report = json.loads(report_path.read_text())
    region = {(int(r), int(c)) for g in report["regions"] for r, c in g["cells"]}
    return cells, region


def _draw_stratum(
    cells: list[CellPairs], scenario: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, float]:
    """One simulated map of a stratum: (sim outcomes, hidden real outcomes), and the truth."""
    sims, reals = [], []
    real_rates = np.array([c.real.mean() for c in cells])
    if scenario == "disagree":
        real_rates = rng.permutation(real_rates)
    for index, c in enumerate(cells):
        k = c.sim.size
        pick = rng.integers(0, k, k)
        sims.append(c.sim[pick])
        if scenario == "paired":
            reals.append(c.real[pick])
        else:
            reals.append((rng.random(k) < real_rates[index]).astype(float))
    truth = float(real_rates.mean())
    return np.concatenate(sims), np.concatenate(reals), truth


def _expected_real_width(theta: float, n: int, alpha: float) -> float:
    """Mean Agresti-Coull width at ``n`` trials of rate ``theta`` (exact over the binomial)."""
    from scipy.stats import binom

    k = np.arange(n + 1)
    centre = (k + 2.0) / (n + 4.0)
    half = sim2real._z(alpha) * np.sqrt(centre * (1 - centre) / (n + 4.0))
    width = np.minimum(1, centre + half) - np.maximum(0, centre - half)
    return float(np.sum(binom.pmf(k, n, theta) * width))


def _equal_width_trials(theta: float, width: float, alpha: float) -> float:
    """Real-only trials whose mean width equals ``width`` (linear between integers)."""
    previous = _expected_real_width(theta, 1, alpha)
    for n in range(2, 2000):
        current = _expected_real_width(theta, n, alpha)
        if current <= width:
            return n - 1 + (previous - width) / (previous - current)
        previous = current
    return math.inf


def study_row(
    cells: list[CellPairs], scenario: str, n: int, repeats: int, alpha: float, seed: int
) -> dict:
    """Coverage and widths of the three intervals over ``repeats`` simulated studies."""
    rng = np.random.default_rng([seed, n, SCENARIOS.index(scenario)])
    hits = {"ppi": 0, "ppi-finite": 0, "real-only": 0}
    widths = {"ppi": [], "ppi-finite": [], "real-only": []}
    lams, pair_r, truths = [], [], []
    for _ in range(repeats):
        sim, real, truth = _draw_stratum(cells, scenario, rng)
        chosen = rng.choice(sim.size, n, replace=False)
        rest = np.setdiff1d(np.arange(sim.size), chosen)
        y, f, f_sim = real[chosen], sim[chosen], sim[rest]
        estimates = {
            "ppi": sim2real.ppi_rate(y, f, f_sim, alpha),
            "ppi-finite": sim2real.ppi_rate_finite(y, f, f_sim, alpha),
            "real-only": sim2real.real_only_rate(y, alpha),
        }
        for name, e in estimates.items():
            hits[name] += e.low <= truth <= e.high
            widths[name].append(e.width)
        lams.append(estimates["ppi"].lam)
        r = sim2real.pearson_r(sim, real)
        pair_r.append(0.0 if r is None else r)
        truths.append(truth)
    theta = float(np.mean(truths))
    ppi_width = float(np.mean(widths["ppi"]))
    equal = _equal_width_trials(theta, ppi_width, alpha)
    row = {
        "scenario": scenario,
        "n": n,
        "truth": theta,
        "pair_r": float(np.mean(pair_r)),
        "lam": float(np.mean(lams)),
        "repeats": repeats,
        "equal_width_real_trials": equal,
        "saved": 1.0 - n / equal,
    }
    for name in hits:
        row[f"coverage_{name}"] = hits[name] / repeats
        row[f"width_{name}"] = float(np.mean(widths[name]))
    return row


def _print_rows(label: str, rows: list[dict]) -> None:
    print(f"\n## {label}")
    print(
        "| scenario | stratum | real trials | truth | pair r | lambda | coverage PPI | "
        "coverage PPI finite | coverage real-only | width PPI | width real-only | "
        "width ratio | real-only trials for PPI's width | saved |"
    )
    print("|" + "---|" * 14)
    for row in rows:
        cov = [row[f"coverage_{m}"] for m in ("ppi", "ppi-finite", "real-only")]
        ses = [math.sqrt(c * (1 - c) / row["repeats"]) for c in cov]
        print(
            f"| {row['scenario']} | {row['stratum']} | {row['n']} | {row['truth']:.3f} | "
            f"{row['pair_r']:.2f} | {row['lam']:.2f} | "
            + " | ".join(f"{c:.3f} ± {se:.3f}" for c, se in zip(cov, ses, strict=True))
            + f" | {row['width_ppi']:.3f} | {row['width_real-only']:.3f} | "
            f"{row['width_ppi'] / row['width_real-only']:.2f} | "
            f"{row['equal_width_real_trials']:.1f} | {100 * row['saved']:+.0f}% |"
        )


def study(args: argparse.Namespace) -> int:
    """Run the simulation study over every real map given."""
    results = []
    for real_dir in args.real or [DATA / n for n in ("robot", "robot-strong", "robot-texture")]:
        cells, region = load_pairs(args.sim, real_dir)
        rows = []
        started, cpu = time.perf_counter(), time.process_time()
        for scenario in SCENARIOS:
            for stratum in STRATA:
                chosen = [c for c in cells if (c.cell in region) == (stratum == "region")]
                for n in args.n:
                    row = study_row(chosen, scenario, n, args.repeats, args.alpha, args.seed)
                    rows.append({**row, "stratum": stratum, "real_map": real_dir.name})
        _print_rows(f"real stand-in {real_dir.name} (sim map {args.sim.name})", rows)
        wall, used = time.perf_counter() - started, time.process_time() - cpu
        print(f"\n{len(rows)} rows x {args.repeats} studies: {wall:.0f} s wall, {used:.0f} s CPU")
        results += rows
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0


def run_sheet(args: argparse.Namespace) -> int:
    """Run a sheet's trials on the stand-in and fill its CSV (outcome 1 = failed)."""
    from pytest_pbs.policies import open_policy
    from pytest_pbs.run.rollout import run_rollout
    from pytest_pbs.sim import load_scene

    plan = json.loads((args.folder / "trials.plan.json").read_text())
    scene = load_scene("tabletop", image_size=64, domain_shift=args.shift)
    policy = open_policy(str(args.policy), scene=scene, device="cpu", num_threads=1)
    rows = [["trial_id", "code", "outcome", "note"]]
    started, cpu = time.perf_counter(), time.process_time()
    for trial in plan["trials"]:  # what the sheet shows: position and seed, nothing else
        policy.reset()
        result = run_rollout(scene, policy, (trial["x"], trial["y"]), seed=trial["seed"])
        outcome = "" if result.error else str(int(result.failed))
        note = f"stand-in {args.shift}" + (f"; error: {result.error}" if result.error else "")
        rows.append([trial["id"], trial["code"], outcome, note])
    scene.close()
    out = args.folder / "trials.csv"
    with out.open("w", newline="") as stream:
        csv.writer(stream, lineterminator="\n").writerows(rows)
    wall, used = time.perf_counter() - started, time.process_time() - cpu
    print(
        f"ran {len(rows) - 1} trials on the '{args.shift}' stand-in: {wall:.0f} s wall, "
        f"{used:.0f} s CPU; wrote {out}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Parse the subcommand and run it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("study", help="the simulation study")
    s.add_argument("--sim", type=Path, default=DATA / "example", help="the simulated map")
    s.add_argument(
        "--real",
        type=Path,
        action="append",
        help="a stand-in's map (repeatable; default robot, robot-strong, robot-texture)",
    )
    s.add_argument("--n", type=int, nargs="+", default=[10, 20, 40])
    s.add_argument("--repeats", type=int, default=2000)
    s.add_argument("--alpha", type=float, default=0.05)
    s.add_argument("--seed", type=int, default=38)
    s.add_argument("--json", type=Path, default=None)
    s.set_defaults(run=study)
    r = sub.add_parser("run-sheet", help="run a sheet's trials on the stand-in")
    r.add_argument("folder", type=Path, help="the folder 'pytest-pbs trials' wrote")
    r.add_argument("--shift", default="robot")
    r.add_argument("--policy", type=Path, default=REPO / "examples/checkpoints/act_tabletop")
    r.set_defaults(run=run_sheet)
    args = parser.parse_args(argv)
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
