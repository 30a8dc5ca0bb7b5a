"""Exhaustive ground truth of the bundled policy: a fine grid over the workspace.

Runs the example PBS test on an ``N x N`` fine grid (default 14 x 14: cells about the size of
the distractor's 4 cm footprint) with ``K`` rollouts per fine cell, then stores the per-cell
failure rates as a truth map for ``pytest-pbs simulate --truth`` and
``benchmarks/search_eval.py --truth``, plus the rollout log it came from.

Cells the scene admits no placement in get the failure rate of the rest of the workspace
(a distractor cannot be there, so it cannot make the policy fail there); they are listed in
the sidecar JSON.

Usage::

    python benchmarks/ground_truth.py --grid 14 --k 12 --workers 2      # ~2,350 rollouts
    # LIBERO (from its venv): the example test and a LIBERO checkpoint
    .venv-libero/bin/python benchmarks/ground_truth.py --test examples/libero --grid 14 --k 10 \
        --policy examples/libero/checkpoints/act_libero_spatial0_far \
        --out benchmarks/data/libero_far_truth
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "benchmarks" / "data"


def main(argv: list[str] | None = None) -> int:
    """Run the fine-grid evaluation and write the truth map."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=14)
    parser.add_argument("--k", type=int, default=12)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--policy", type=Path, default=None, help="default: the bundled one")
    parser.add_argument("--out", type=Path, default=DATA / "tabletop_truth")
    parser.add_argument(
        "--test",
        default="examples/test_bundled_policy.py",
        help="the PBS test to run (relative to the repo; e.g. examples/libero)",
    )
    parser.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="keep the PBS run in this folder (git-ignored .pbs/... is a good place) and resume"
        " it when it is there: an interrupted hour of LIBERO rollouts is not lost",
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()

    with tempfile.TemporaryDirectory() as scratch:
        tmp = str(args.keep) if args.keep is not None else scratch
        resume = args.keep is not None and any(Path(tmp).glob("*.journal"))
        command = [
            sys.executable,
            "-m",
            "pytest",
            str(REPO / args.test),
            f"--pbs-grid={args.grid}",
            f"--pbs-k={args.k}",
            f"--pbs-seed={args.seed}",
            f"--pbs-report={tmp}",
            "--pbs-permutations=99",
            "-n",
            str(args.workers),
            "-q",
            "-p",
            "no:cacheprovider",
        ]
        if args.policy is not None:
            command.append(f"--pbs-policy={args.policy}")
        if resume:
            command.append("--pbs-resume")
        print("$", " ".join(command), flush=True)
        code = subprocess.call(command, cwd=REPO)
        if code not in (0, 1):
            print(f"ground_truth: the run failed (pytest exit {code})", file=sys.stderr)
            return code
        (report_path,) = Path(tmp).glob("*.report.json")
        (log_path,) = Path(tmp).glob("*.rollouts.jsonl")
        report = json.loads(report_path.read_text())
        n = args.grid
        counts = np.zeros((n, n))
        failures = np.zeros((n, n))
        for cell in report["cells"]:
            counts[cell["row"], cell["col"]] = cell["n"]
            failures[cell["row"], cell["col"]] = cell["failures"]
        empty = counts == 0
        base = failures[~empty].sum() / counts[~empty].sum()
        truth = np.where(empty, base, failures / np.maximum(counts, 1))
        args.out.parent.mkdir(parents=True, exist_ok=True)
        np.save(args.out.with_suffix(".npy"), truth)
        shutil.copy(log_path, args.out.with_suffix(".rollouts.jsonl"))
        meta = {
            "grid": n,
            "k": args.k,
            "seed": args.seed,
            "workspace": report["workspace"],
            "policy": report.get("policy"),
            "n_rollouts": report["n_rollouts"],
            "n_errors": report["n_errors"],
            "fr": report["fr"],
            "infeasible_cells": [[int(r), int(c)] for r, c in zip(*np.nonzero(empty), strict=True)],
            "filled_with": float(base),
            "test": args.test,
            "wall_s": round(time.perf_counter() - start, 1),
            "cpu_s_children": round(
                resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
                + resource.getrusage(resource.RUSAGE_CHILDREN).ru_stime,
                1,
            ),
        }
        args.out.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    print(
        f"ground_truth: FR {meta['fr']:.3f} over {meta['n_rollouts']} rollouts in "
        f"{n * n - len(meta['infeasible_cells'])} of {n * n} cells, {meta['wall_s']:.0f} s wall, "
        f"{meta['cpu_s_children']:.0f} s CPU (pytest and its workers); wrote "
        f"{args.out.with_suffix('.npy')} (+ .json, .rollouts.jsonl)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
