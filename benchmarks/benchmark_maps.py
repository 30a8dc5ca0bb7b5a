"""The two bundled benchmarks' maps side by side: ``docs/figures/benchmark_maps.png``.

Reads only committed files: each benchmark's 14 x 14 exhaustive ground truth
(``benchmarks/data/*_truth.npy`` + ``.json``, from ``benchmarks/ground_truth.py``) and the
LIBERO PBS runs (the 7 x 7, K = 20 map and the re-evaluation after each mitigation round, from
``make demo-libero`` and ``examples/libero/mitigate_libero.py``). Cells the scene admits no
distractor in are grey. Failure rates share one colour scale.

Usage::

    .venv/bin/python benchmarks/benchmark_maps.py [--out docs/figures/benchmark_maps.png]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "benchmarks" / "data"
LIBERO = REPO / "docs" / "libero-demo"
STEM = "test_libero_pbs__test_libero_policy_has_no_blind_spot"


def truth_panel(name: str) -> tuple[np.ndarray, str]:
    """A truth map with its infeasible cells masked, and its caption."""
    truth = np.load(DATA / f"{name}_truth.npy")
    meta = json.loads((DATA / f"{name}_truth.json").read_text())
    masked = truth.copy()
    for row, col in meta["infeasible_cells"]:
        masked[row, col] = np.nan
    feasible = truth.size - len(meta["infeasible_cells"])
    caption = (
        f"14 x 14 ground truth, K = {meta['k']}\n{meta['n_rollouts']} rollouts in {feasible} "
        f"cells\nFR {meta['fr']:.3f}\n"
    )
    return masked, caption


def report_panel(path: Path, title: str) -> tuple[np.ndarray, str]:
    """A PBS run's per-cell failure rates (NaN where no rollout ran), and its caption."""
    from pytest_pbs.core.gate.runs import RunSummary

    report = json.loads(path.read_text())
    run = RunSummary.from_report(report, str(path))
    with np.errstate(invalid="ignore", divide="ignore"):
        rates = np.where(run.n > 0, run.failures / run.n, np.nan)
    regions = sum(len(region["cells"]) for region in report["regions"])
    caption = (
        f"{title}\n{report['n_rollouts']} rollouts, FR {report['fr']:.3f}\n"
        f"scan p {report['scan_p']:.3f}, Moran's I {report['morans_i']:.2f}\n"
        f"{regions or 'no'} cells in a region"
    )
    return rates, caption


def panels() -> list[tuple[str, np.ndarray, str]]:
    """``(row label, rates, caption)`` of every panel that has its files."""
    out: list[tuple[str, np.ndarray, str]] = []
    for name, label in (("tabletop", "MuJoCo tabletop"), ("libero_far", "LIBERO spatial 0")):
        if (DATA / f"{name}_truth.npy").is_file():
            out.append((label, *truth_panel(name)))
    runs = [
        (LIBERO / "blind-spot" / f"{STEM}.report.json", "7 x 7, K = 20 (seed 0)"),
        (LIBERO / "mitigation" / "after.report.json", "after round 1, K = 10"),
        (LIBERO / "mitigation" / "after_round2.report.json", "after round 2, K = 10"),
    ]
    out += [("LIBERO spatial 0", *report_panel(p, t)) for p, t in runs if p.is_file()]
    return out


def main(argv: list[str] | None = None) -> int:
    """Draw the figure; 0 on success."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = REPO / "docs" / "figures" / "benchmark_maps.png"
    parser.add_argument("--out", type=Path, default=default)
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    found = panels()
    fig, axes = plt.subplots(1, len(found), figsize=(3.2 * len(found), 3.9), squeeze=False)
    cmap = matplotlib.colormaps["viridis"].copy()
    cmap.set_bad("#d0d0d0")
    image = None
    for ax, (label, rates, caption) in zip(axes[0], found, strict=True):
        image = ax.imshow(rates, origin="lower", cmap=cmap, vmin=0.0, vmax=1.0)
        ax.set_title(f"{label}\n{caption}", fontsize=7.5)
        ax.set_xticks([])
        ax.set_yticks([])
    if image is not None:
        fig.colorbar(image, ax=axes[0].tolist(), shrink=0.8, label="failure rate")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110, bbox_inches="tight")
    print(f"benchmark_maps: {len(found)} panels -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
