"""``pytest-pbs trials REPORT``: choose the real trials that confirm a blind spot; print a sheet."""

from __future__ import annotations

import argparse
from pathlib import Path

from pytest_pbs.commands import refuse_output_onto_input
from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.errors import PbsInputError

HELP = "choose real-robot trials in and outside a report's blind spot; write a sheet and a CSV"

_EPILOG = """\
REPORT is a report JSON (<stem>.report.json beside its <stem>.rollouts.jsonl) or a report
folder holding exactly one (pytest ... --pbs-report=DIR). The trials are drawn from the
simulated rollouts, without replacement: a share in the blind spot's cells, the rest (the
control set) in the other cells, split for the difference of the two rates (at least a
quarter each). Each real trial keeps the position and seed of the rollout it came from (its
simulated partner). Written to --out (default REPORT's folder/trials):
  trials.sheet.html     printable sheet: placement picture, run order, blinding codes
  trials.placement.png  the placement picture alone
  trials.csv            to fill in: trial_id,code,outcome,note (outcome 1 failed, 0 succeeded)
  trials.plan.json      strata and partner outcomes (kept off the sheet: the trials stay blind)
Then: pytest-pbs real REPORT DIR/trials.csv
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.epilog = _EPILOG
    parser.add_argument("report", metavar="REPORT", help="report JSON or report folder")
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--n", type=int, default=None, metavar="N", help="real trials (default 40)")
    size.add_argument(
        "--precision",
        type=float,
        default=None,
        metavar="H",
        help="instead of --n: enough trials for a real-only interval half-width of H per stratum",
    )
    parser.add_argument("--out", metavar="DIR", help="output folder (default REPORT's/trials)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the draws and codes (0)")
    parser.add_argument("--alpha", type=float, default=0.05, help="1 - coverage (default 0.05)")
    parser.add_argument(
        "--force", action="store_true", help="overwrite a trials.csv that already has outcomes"
    )


def resolve_report(spec: str) -> Path:
    """The report JSON ``spec`` names: the file itself, or a folder's only ``*.report.json``."""
    path = Path(spec)
    if path.is_dir():
        found = sorted(path.glob("*.report.json"))
        if len(found) != 1:
            names = ", ".join(p.name for p in found) or "none"
            raise PbsInputError(
                f"{path}: a report folder must hold exactly one *.report.json (found {names}); "
                "name the report file"
            )
        return found[0]
    if not path.is_file():
        raise PbsInputError(f"{path}: file not found")
    return path


def _has_outcomes(csv_path: Path) -> bool:
    from pytest_pbs.core.files import read_text

    if not csv_path.is_file():
        return False
    lines = read_text(csv_path, "trial CSV").splitlines()[1:]
    return any(len(line.split(",")) > 2 and line.split(",")[2].strip() for line in lines)


def _load(report_path: Path) -> tuple[ReportJson, list[RolloutRecord]]:
    from pytest_pbs.commands.report import sibling_log
    from pytest_pbs.core.records import read_rollout_log
    from pytest_pbs.report.json_report import read_report

    report = read_report(report_path)
    log = sibling_log(report_path)
    if log is None:
        raise PbsInputError(
            f"{report_path}: no rollout log beside it (<stem>.rollouts.jsonl): real trials are "
            "drawn from the simulated rollouts and their seeds"
        )
    _, records = read_rollout_log(log)
    return report, records


def run(args: argparse.Namespace) -> int:
    """Choose the trials and write the sheet; 0 on success."""
    from pytest_pbs.core.real_trials import build_plan
    from pytest_pbs.report.trial_sheet import SHEET_FILES, write_trial_sheet
    from pytest_pbs.results.emit import read_top_view

    report_path = resolve_report(args.report)
    out = Path(args.out) if args.out else report_path.parent / "trials"
    outputs = [(f"--out {out}", out / name) for name in SHEET_FILES.values()]
    refuse_output_onto_input([("REPORT", report_path)], outputs)
    if _has_outcomes(out / SHEET_FILES["csv"]) and not args.force:
        raise PbsInputError(
            f"{out / SHEET_FILES['csv']} already holds outcomes; a new sheet would replace it. "
            "Choose another --out, or pass --force"
        )
    report, records = _load(report_path)
    total = 40 if args.n is None and args.precision is None else args.n
    plan = build_plan(
        report,
        records,
        total=total,
        half_width=args.precision,
        seed=args.seed,
        alpha=args.alpha,
        source=report_path.name,
    )
    try:
        written = write_trial_sheet(plan, out, read_top_view(report, report_path))
    except OSError as exc:
        raise PbsInputError(f"cannot write the sheet ({exc})") from None
    counts = {s: sum(t.stratum == s for t in plan.trials) for s in ("region", "outside")}
    expected = plan.meta["allocation"]["expected_half_width"]
    print(
        f"pytest-pbs trials: {len(plan.trials)} real trials: {counts['region']} in the blind spot "
        f"({len(plan.region_cells)} cells), {counts['outside']} outside; expected real-only "
        f"half-widths {expected['region']:.2f} / {expected['outside']:.2f}"
    )
    for path in written:
        print(f"pytest-pbs trials: wrote {path}")
    return 0
