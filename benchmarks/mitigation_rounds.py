"""Mitigation rounds 1..R on the bundled policy: FR, in-region FR and region LLR per round.

Each round is the real loop of ``make mitigate``, i.e. ``pytest-pbs mitigate`` (uncover ->
manifest -> collect expert demonstrations inside the found regions -> LoRA fine-tune on top of
the previous round's merged weights -> re-evaluate on fresh seeds); this script runs it with
``--rounds R`` and then reads every round's before/after report to print the table and draw
the PNG. Two in-region figures per
round: inside the region that round mitigated (the cells its demos were collected in), and
inside round 1's region (the blind spot the loop started from), so a region that moves shows.

    python benchmarks/mitigation_rounds.py [--rounds 3] [--k 6] [--demos 50] [--steps 200]
    python benchmarks/mitigation_rounds.py --tabulate-only   # re-read a finished run
    # the LIBERO loop's rounds (examples/libero/mitigate_libero.py --rounds 2 ...)
    python benchmarks/mitigation_rounds.py --tabulate-only --rounds 2 --name libero \
        --out .pbs/libero-mitigation-far

A round run with ``--later-rounds-select`` mitigated the cells of its ``roundR/target/``
re-analysis (not the previous run's significant regions); those are its "region mitigated".
Every row also gives Moran's I and the LLR of the Kneedle region of that evaluation (the
paper's rounds table reports this LLR: it stays defined when nothing is significant), computed
from the rollout log with the run's own seed.

Writes ``benchmarks/data/mitigation_rounds.json``, ``benchmarks/data/mitigation_rounds_output.txt``
and ``docs/figures/mitigation_rounds.png``. CPU-heavy (about 14 minutes per round at the
defaults on this 2-core machine at load 6-8); run it under ``nice`` in the background. The
loop runs with one torch thread (``OMP_NUM_THREADS=1`` unless set): on a shared machine a
multi-threaded fine-tune crawled (100 LoRA steps in about 45 minutes at load 12, against 1.2
steps/s with one thread).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

if TYPE_CHECKING:
    from pytest_pbs.core.documents import ReportJson

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "benchmarks" / "data"
FIGURE = ROOT / "docs" / "figures" / "mitigation_rounds.png"


def _report(folder: Path) -> dict[str, Any] | None:
    found = sorted(folder.glob("*.report.json"))
    return json.loads(found[0].read_text()) if found else None


def _region(report: dict[str, Any]) -> list[tuple[int, int]]:
    return sorted({(int(r), int(c)) for reg in report.get("regions", []) for r, c in reg["cells"]})


def cells_llr(report: dict[str, Any], cells: list[tuple[int, int]]) -> float:
    """LLR of the set ``cells`` in a report's map (0 when they fail less than the rest)."""
    from pytest_pbs.core.gate.runs import RunSummary
    from pytest_pbs.core.stats.llr import set_llr

    run = RunSummary.from_report(report, "a round's report")
    mask = np.zeros(run.n.shape, dtype=bool)
    for row, col in cells:
        mask[row, col] = True
    return set_llr(mask, run.failures, run.n)


def kneedle_llr(folder: Path) -> float | None:
    """LLR of the Kneedle region of the run in ``folder`` (its rollout log, its own settings);
    ``None`` when Kneedle finds no knee (as on a map whose region dominates every other cell)."""
    from pytest_pbs.core.analysis import analyze
    from pytest_pbs.core.records import read_rollout_log
    from pytest_pbs.core.workspace import Grid

    logs = sorted(folder.glob("*.rollouts.jsonl"))
    if not logs:
        return None
    header, records = read_rollout_log(logs[0])
    if header is None or header.workspace is None or header.grid is None:
        return None
    grid = Grid(header.workspace, header.grid)
    found = analyze(records, grid, select="kneedle", permutations=0, seed=header.seed or 0)
    return found.region_llr if found.regions else None


def tabulate(work: Path, rounds: int) -> list[dict[str, Any]]:
    """One row per evaluation (round 0 = the uncover run, round r = after r fine-tunes)."""
    from pytest_pbs.mitigation.summary import split_failure_rate

    first = _report(work / "round1" / "before")
    if first is None:
        raise SystemExit(f"mitigation_rounds: no uncover report under {work / 'round1'}")
    first_region = _region(first)
    rows: list[dict[str, Any]] = []
    evaluations = [(0, first, first_region, work / "round1" / "before")]
    for number in range(1, rounds + 1):
        before = _report(work / f"round{number}" / "before") if number == 1 else evaluations[-1][1]
        target = _report(work / f"round{number}" / "target")  # --later-rounds-select
        after_dir = work / f"round{number}" / "after"
        after = _report(after_dir)
        if after is None or before is None:
            break
        evaluations.append((number, after, _region(target or before), after_dir))
    for number, report, mitigated, folder in evaluations:
        document = cast("ReportJson", report)
        inside, _ = split_failure_rate(document, mitigated)
        inside_first, outside_first = split_failure_rate(document, first_region)
        rows.append(
            {
                "round": number,
                "fr": report["fr"],
                "fr_in_mitigated_region": inside,
                "mitigated_region_cells": len(mitigated),
                "fr_in_round1_region": inside_first,
                "fr_outside_round1_region": outside_first,
                "region_llr": report.get("region_llr"),
                "round1_region_llr": cells_llr(report, first_region),
                "kneedle_llr": kneedle_llr(folder),
                "morans_i": report.get("morans_i"),
                "morans_p": report.get("morans_p_clustering"),
                "scan_p": report.get("scan_p"),
                "verdict": (report.get("verdict") or {}).get("label"),
                "regions_found": [len(r["cells"]) for r in report.get("regions", [])],
                "n_rollouts": report.get("n_rollouts"),
            }
        )
    return rows


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of ``rows``."""
    lines = [
        "| round | FR | in-region FR (region mitigated, cells) | FR in round-1 region | "
        "FR outside round-1 region | region LLR | round-1 region LLR | Kneedle-region LLR | "
        "Moran's I (p) | scan p | regions found (cells) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['round']} | {_fmt(row['fr'])} | {_fmt(row['fr_in_mitigated_region'])} "
            f"({row['mitigated_region_cells']}) | {_fmt(row['fr_in_round1_region'])} | "
            f"{_fmt(row['fr_outside_round1_region'])} | {_fmt(row['region_llr'], 1)} | "
            f"{_fmt(row['round1_region_llr'], 1)} | "
            f"{_fmt(row['kneedle_llr'], 1) if row['kneedle_llr'] is not None else 'no knee'} | "
            f"{_fmt(row['morans_i'], 2)} "
            f"({_fmt(row['morans_p'])}) | {_fmt(row['scan_p'])} | "
            f"{row['regions_found'] or 'none'} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """FR, in-region FR (left axis) and region LLR (right axis) against the round."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rounds = [row["round"] for row in rows]
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.plot(rounds, [row["fr"] for row in rows], "o-", label="FR (whole grid)")
    ax.plot(
        rounds,
        [row["fr_in_mitigated_region"] for row in rows],
        "s-",
        label="FR in the region mitigated that round",
    )
    ax.plot(
        rounds,
        [row["fr_in_round1_region"] for row in rows],
        "^--",
        label="FR in round 1's region",
    )
    ax.set_xlabel("fine-tune rounds (0 = before any)")
    ax.set_ylabel("failure rate")
    ax.set_xticks(rounds)
    ax.set_ylim(0, 1)
    twin = ax.twinx()
    twin.bar(rounds, [row["region_llr"] or 0.0 for row in rows], width=0.25, alpha=0.25, color="k")
    twin.set_ylabel("region LLR (bars)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main() -> int:
    """Run the loop (unless ``--tabulate-only``), then write the table, JSON and PNG."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--k", type=int, default=6, help="rollouts per cell of every PBS run")
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--demos", type=int, default=50, help="expert demonstrations per round")
    parser.add_argument("--steps", type=int, default=200, help="LoRA steps per round")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / ".pbs" / "mitigation_rounds")
    parser.add_argument("--tabulate-only", action="store_true")
    parser.add_argument(
        "--name",
        default="",
        help="suffix of the output files (libero: mitigation_rounds_libero.*), for another run",
    )
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="pass --reuse to pytest-pbs mitigate (finished stages kept)",
    )
    args = parser.parse_args()
    start = time.perf_counter()
    if not args.tabulate_only:
        # what `make mitigate MITIGATE_OUT=... MITIGATE_ARGS=...` runs
        command = [
            "make",
            "-s",
            "mitigate",
            f"MITIGATE_OUT={args.out}",
            f"MITIGATE_ARGS=--rounds={args.rounds} --k={args.k} --grid={args.grid} "
            f"--demos={args.demos} --steps={args.steps} --workers={args.workers}"
            + (" --reuse" if args.reuse else ""),
        ]
        print("mitigation_rounds: $", " ".join(command), flush=True)
        env = dict(os.environ)
        env.setdefault("OMP_NUM_THREADS", "1")
        code = subprocess.call(command, cwd=ROOT, env=env)
        if code != 0:
            print(f"mitigation_rounds: make mitigate exited {code}; tabulating what exists")
    wall = time.perf_counter() - start
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    rows = tabulate(args.out / "mitigation", args.rounds)
    settings = {
        "grid": args.grid,
        "k": args.k,
        "demos_per_round": args.demos,
        "lora_steps_per_round": args.steps,
        "rounds": args.rounds,
    }
    if args.tabulate_only:  # the run's own settings are in its mitigation.json, not these flags
        settings = {"rounds": args.rounds, "settings": str(args.out / "mitigation.json")}
    text = table(rows)
    what = f"{args.out}" if args.name else "bundled ACT policy on the tabletop scene"
    header = f"mitigation rounds, {what}, {settings}\n" + (
        ""
        if args.tabulate_only
        else f"wall {wall:.0f} s, CPU of the child processes "
        f"{usage.ru_utime + usage.ru_stime:.0f} s, load at the end {os.getloadavg()}\n"
    )
    print(header + text, flush=True)
    DATA.mkdir(parents=True, exist_ok=True)
    payload = {"settings": settings, "rows": rows}
    stage_file = args.out / "mitigation.json"
    if stage_file.is_file():
        payload["stage_seconds"] = json.loads(stage_file.read_text()).get("stage_seconds")
    suffix = f"_{args.name}" if args.name else ""
    (DATA / f"mitigation_rounds{suffix}.json").write_text(json.dumps(payload, indent=1) + "\n")
    if not args.tabulate_only or args.name:
        (DATA / f"mitigation_rounds{suffix}_output.txt").write_text(header + text + "\n")
    figure = FIGURE.with_name(f"mitigation_rounds{suffix}.png")
    title = (
        f"Mitigation rounds ({args.name})"
        if args.name
        else "Mitigation rounds on the bundled policy"
    )
    plot(rows, figure, title)
    print(f"mitigation_rounds: wrote {figure.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
