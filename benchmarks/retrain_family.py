"""How far a retrain moves the bundled policy's blind-spot map: the retrain family's table.

The bundled recipe trained again with other training seeds on the same demonstrations (and once
on demonstrations with a wider left-out strip, the regression) is mapped by the main job (7 x 7,
K = 20, the bundled scene) with two run seeds each; ``benchmarks/data/retrains/`` holds the maps
(report JSON, rollout log, manifest) and the training summaries. This script prints, from those
files:

1. every map: failure rate, the selected region (cells, LLR), scan p, and the cells it adds to
   or drops from the bundled checkpoint's region (run seed 0);
2. the spread between training seeds (the family, one run seed) beside the spread between two
   run seeds of one checkpoint (rollout noise): failure rate, region size, region LLR, and
   cell by cell (the largest difference, how many cells differ by >= 0.3, and the ratio of the
   cells' variance across maps to the binomial variance p (1 - p) / K they would have from
   rollout noise alone);
3. the regression against the family.

Usage::

    python benchmarks/retrain_family.py                  # the table, from the committed maps
    python benchmarks/retrain_family.py --map --ckpt-root .pbs/train/ckpt --seeds 0 1
                                                        # map checkpoints again (about 5 min
                                                        # each on 2 busy cores, -n 2)
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "benchmarks" / "data" / "retrains"
MAPS = DATA / "maps"
STEM = "test_bundled_policy__test_policy_has_no_blind_spot"
#: The checkpoints trained on the bundled demonstrations (``bundled``: the shipped CPU run).
FAMILY = ("bundled", "act_s0", "act_s1", "act_s2", "act_s3", "act_s4")
REGRESSION = ("act_maxx020_s0", "act_mtd026_s0", "act_mpd016_s0")
#: A cell difference counted as large (the issue's measure).
LARGE = 0.3
#: Files of a report folder kept in the repository (the figures and the HTML are not).
KEPT = (".report.json", ".rollouts.jsonl", ".manifest.json")


@dataclass(frozen=True)
class MapSummary:
    """One main-job map: its figures and its cell rates (NaN where a cell has no rollouts)."""

    name: str
    run_seed: int
    fr: float
    failures: int
    rollouts: int
    region: frozenset[tuple[int, int]]
    region_llr: float
    scan_p: float
    rates: np.ndarray
    k: int


def load_map(folder: Path, name: str, run_seed: int) -> MapSummary:
    """Read a report folder written by ``pytest --pbs-report`` (one PBS test)."""
    report = json.loads((folder / f"{STEM}.report.json").read_text())
    grid = int(report["grid"])
    rates = np.full((grid, grid), np.nan)
    region: set[tuple[int, int]] = set()
    for cell in report["cells"]:
        if cell["n"]:
            rates[cell["row"], cell["col"]] = cell["failures"] / cell["n"]
        if cell.get("region") is not None:
            region.add((cell["row"], cell["col"]))
    return MapSummary(
        name=name,
        run_seed=run_seed,
        fr=float(report["fr"]),
        failures=int(report["failures"]),
        rollouts=int(report["n_rollouts"]),
        region=frozenset(region),
        region_llr=float(report["region_llr"] or 0.0),
        scan_p=float(report["scan_p"]),
        rates=rates,
        k=int(report["settings"]["k"]),
    )


def load_all(root: Path = MAPS) -> dict[tuple[str, int], MapSummary]:
    """Every map under ``root`` (folders ``<name>_run<seed>``)."""
    maps: dict[tuple[str, int], MapSummary] = {}
    for folder in sorted(root.glob("*_run*")):
        name, _, seed = folder.name.rpartition("_run")
        if (folder / f"{STEM}.report.json").is_file():
            maps[(name, int(seed))] = load_map(folder, name, int(seed))
    return maps


def _cells(cells: frozenset[tuple[int, int]]) -> str:
    return " ".join(f"r{r}c{c}" for r, c in sorted(cells)) or "-"


def print_maps(maps: dict[tuple[str, int], MapSummary]) -> None:
    """Table 1: every map, and its region against the bundled checkpoint's (run seed 0)."""
    ref = maps.get(("bundled", 0))
    print("## Every map (7 x 7, K = 20); region against bundled, run seed 0\n")
    print(
        "| checkpoint | run seed | FR | failures | region cells | region LLR | scan p "
        "| added | dropped |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for (name, seed), m in sorted(maps.items(), key=lambda kv: (_order(kv[0][0]), kv[0][1])):
        added = _cells(m.region - ref.region) if ref else "?"
        dropped = _cells(ref.region - m.region) if ref else "?"
        print(
            f"| {name} | {seed} | {m.fr:.3f} | {m.failures}/{m.rollouts} | {len(m.region)} | "
            f"{m.region_llr:.1f} | {m.scan_p:.3f} | {added} | {dropped} |"
        )
    print()


def _order(name: str) -> int:
    names = FAMILY + REGRESSION
    return names.index(name) if name in names else len(names)


def pair_stats(a: MapSummary, b: MapSummary) -> dict[str, float]:
    """How two maps differ: FR, region size and LLR, the region's symmetric difference, cells."""
    both = ~np.isnan(a.rates) & ~np.isnan(b.rates)
    diff = np.abs(a.rates - b.rates)[both]
    return {
        "fr": abs(a.fr - b.fr),
        "cells": abs(len(a.region) - len(b.region)),
        "sym": len(a.region ^ b.region),
        "llr": abs(a.region_llr - b.region_llr),
        "max_cell": float(diff.max()),
        "large": int((diff >= LARGE).sum()),
    }


def dispersion(maps: list[MapSummary]) -> float:
    """Mean over cells of the cells' variance across ``maps`` over the binomial variance
    ``p (1 - p) / K`` at the cell's pooled rate (1: the maps differ by rollout noise alone).
    Cells with pooled rate 0 or 1 carry no information and are left out."""
    rates = np.stack([m.rates for m in maps])
    k = maps[0].k
    pooled = np.nanmean(rates, axis=0)
    spread = np.nanvar(rates, axis=0, ddof=1)
    expected = pooled * (1 - pooled) / k
    keep = (expected > 0) & ~np.isnan(spread)
    return float(np.mean(spread[keep] / expected[keep]))


def _summary_row(label: str, pairs: list[dict[str, float]], ratio: float) -> str:
    def span(key: str, fmt: str) -> str:
        values = [p[key] for p in pairs]
        return f"{format(np.median(values), fmt)} / {format(max(values), fmt)}"

    return (
        f"| {label} | {len(pairs)} | {span('fr', '.3f')} | {span('cells', '.0f')} | "
        f"{span('sym', '.0f')} | {span('llr', '.1f')} | {span('max_cell', '.2f')} | "
        f"{span('large', '.0f')} | {ratio:.2f} |"
    )


def print_spread(maps: dict[tuple[str, int], MapSummary]) -> None:
    """Table 2: between training seeds against between run seeds (rollout noise)."""
    seeds = sorted({s for _, s in maps})
    print("## Spread: training seeds (same run seed) vs run seeds (same checkpoint)\n")
    print(
        "Each cell: median / largest over the pairs. `sym`: cells in one region but not the "
        "other; `>= 0.3`: cells whose rates differ by at least 0.3; dispersion: the cells' "
        "variance across the maps over p (1 - p) / K.\n"
    )
    print(
        "| maps compared | pairs | FR | region size | region sym | region LLR | largest cell "
        "| cells >= 0.3 | dispersion |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for seed in seeds:
        family = [maps[(n, seed)] for n in FAMILY if (n, seed) in maps]
        pairs = [pair_stats(a, b) for a, b in itertools.combinations(family, 2)]
        if pairs:
            label = f"{len(family)} training seeds, run seed {seed}"
            print(_summary_row(label, pairs, dispersion(family)))
        gpu = [m for m in family if m.name != "bundled"]
        pairs = [pair_stats(a, b) for a, b in itertools.combinations(gpu, 2)]
        if pairs:
            label = f"{len(gpu)} GPU training seeds, run seed {seed}"
            print(_summary_row(label, pairs, dispersion(gpu)))
    repeats = [
        (maps[(n, seeds[0])], maps[(n, seeds[1])])
        for n in FAMILY + REGRESSION
        if len(seeds) > 1 and (n, seeds[0]) in maps and (n, seeds[1]) in maps
    ]
    if repeats:
        pairs = [pair_stats(a, b) for a, b in repeats]
        ratio = float(np.mean([dispersion([a, b]) for a, b in repeats]))
        print(_summary_row(f"run seeds {seeds[0]} vs {seeds[1]}, same checkpoint", pairs, ratio))
    control = [maps.get(("bundled", s)) for s in seeds], [maps.get(("act_s0", s)) for s in seeds]
    matched = [(a, b) for a, b in zip(*control, strict=True) if a and b]
    if matched:
        pairs = [pair_stats(a, b) for a, b in matched]
        ratio = float(np.mean([dispersion([a, b]) for a, b in matched]))
        print(_summary_row("bundled (CPU) vs act_s0 (GPU), training seed 0", pairs, ratio))
    print()


def print_fr_per_seed(maps: dict[tuple[str, int], MapSummary]) -> None:
    """Table 3: FR and region per checkpoint (mean of the run seeds), the regression too."""
    seeds = sorted({s for _, s in maps})
    print("## Per checkpoint, mean over the run seeds\n")
    print("| checkpoint | FR (per run seed) | region cells (per seed) | region LLR (per seed) |")
    print("|---|---|---|---|")
    for name in FAMILY + REGRESSION:
        ms = [maps[(name, s)] for s in seeds if (name, s) in maps]
        if not ms:
            continue
        frs = ", ".join(f"{m.fr:.3f}" for m in ms)
        cells = ", ".join(str(len(m.region)) for m in ms)
        llrs = ", ".join(f"{m.region_llr:.0f}" for m in ms)
        print(f"| {name} | {np.mean([m.fr for m in ms]):.3f} ({frs}) | {cells} | {llrs} |")
    family = [maps[(n, s)] for n in FAMILY for s in seeds if (n, s) in maps]
    if family:
        frs = [m.fr for m in family]
        sd = np.std(frs, ddof=1) if len(frs) > 1 else float("nan")
        print(
            f"\nFamily FR over all its maps: mean {np.mean(frs):.3f}, SD {sd:.3f}, "
            f"range {min(frs):.3f}-{max(frs):.3f}."
        )
    print()


def print_regression(maps: dict[tuple[str, int], MapSummary]) -> None:
    """Table 4: the regression's cells against the family's range, cell by cell (run seed 0)."""
    for name in REGRESSION:
        for seed in sorted({s for _, s in maps}):
            if (name, seed) not in maps:
                continue
            reg = maps[(name, seed)]
            family = [maps[(n, seed)] for n in FAMILY if (n, seed) in maps]
            rates = np.stack([m.rates for m in family])
            high = np.nanmax(rates, axis=0)
            union = frozenset().union(*(m.region for m in family))
            above = [
                (r, c)
                for r, c in itertools.product(range(rates.shape[1]), range(rates.shape[2]))
                if not np.isnan(reg.rates[r, c]) and reg.rates[r, c] >= high[r, c] + LARGE
            ]
            print(
                f"{name}, run seed {seed}: FR {reg.fr:.3f}; region {len(reg.region)} cells, "
                f"of which outside every family region: {_cells(reg.region - union)}; cells at "
                f">= {LARGE} above the family's highest rate: {_cells(frozenset(above))}"
            )
    print()


def run_maps(ckpt_root: Path, names: list[str], seeds: list[int], workers: int) -> None:
    """Map each checkpoint with each run seed; keep the report JSON, rollout log, manifest."""
    env = dict(os.environ, PYTHONPATH=str(REPO), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    for seed, name in itertools.product(seeds, names):
        ckpt = REPO / "examples/checkpoints/act_tabletop" if name == "bundled" else ckpt_root / name
        tmp = REPO / ".pbs" / "retrain_maps" / f"{name}_run{seed}"
        shutil.rmtree(tmp, ignore_errors=True)
        command = [
            sys.executable, "-m", "pytest", "examples/", f"--pbs-policy={ckpt}",
            "--pbs-grid=7", "--pbs-k=20", f"--pbs-seed={seed}", "-n", str(workers),
            "--pbs-batch=16", f"--pbs-report={tmp}", "-p", "no:cacheprovider", "-p", "no:randomly",
        ]  # fmt: skip
        start, cpu = time.perf_counter(), os.times()
        subprocess.run(command, cwd=REPO, env=env, check=False, capture_output=True)
        used = os.times()
        cpu_s = used.children_user + used.children_system - cpu.children_user - cpu.children_system
        keep_report(tmp, MAPS / f"{name}_run{seed}")
        wall = time.perf_counter() - start
        print(f"{name} run seed {seed}: {wall:.0f} s wall, {cpu_s:.0f} s CPU")


def keep_report(source: Path, target: Path) -> None:
    """Copy the small files of a report folder (see :data:`KEPT`) to ``target``."""
    target.mkdir(parents=True, exist_ok=True)
    for suffix in KEPT:
        shutil.copy2(source / f"{STEM}{suffix}", target / f"{STEM}{suffix}")


def main(argv: list[str] | None = None) -> int:
    """Print the retrain family's table (or map the checkpoints first, ``--map``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", action="store_true", help="run the maps first")
    parser.add_argument("--ckpt-root", type=Path, default=REPO / ".pbs" / "train" / "ckpt")
    parser.add_argument("--names", nargs="*", default=list(FAMILY + REGRESSION))
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--maps", type=Path, default=MAPS, help="folder of the maps to read")
    args = parser.parse_args(argv)
    if args.map:
        run_maps(args.ckpt_root, args.names, args.seeds, args.workers)
    maps = load_all(args.maps)
    if not maps:
        print(f"no maps under {args.maps}")
        return 1
    print_maps(maps)
    print_fr_per_seed(maps)
    print_spread(maps)
    print_regression(maps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
