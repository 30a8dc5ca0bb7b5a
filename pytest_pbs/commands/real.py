"""``pytest-pbs real REPORT trials.csv``: real outcomes in, corrected failure rates out."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from pytest_pbs.commands import refuse_output_onto_input
from pytest_pbs.core.documents import ReportJson
from pytest_pbs.errors import PbsInputError

if TYPE_CHECKING:
    from pytest_pbs.core.real_analysis import RealAnalysis

HELP = "read filled real-trial outcomes; report PPI-corrected and real-only rates, the verdict"

_EPILOG = """\
Give REPORT (the report JSON, or its folder, that 'pytest-pbs trials' drew the sheet from) and
the filled trials.csv; the plan is read from trials.plan.json beside the CSV (or --plan).
Every bad row is reported with its file, line and value: an unknown trial id, an outcome other
than 1 (failed), 0 (succeeded) or empty (not run yet), a trial given twice, a wrong code.
Printed: the real failure rate in the blind spot and outside it by prediction-powered
inference (the simulated rollouts corrected by the paired real trials; power-tuned, CLT
interval), by the real trials alone (Agresti-Coull) and by plain PPI with a finite-sample
interval; the contrast (is the blind spot real?) both ways; the sim-real agreement. Several
REPORT CSV pairs (policies or rounds) add their agreement: Pearson r and MMRV.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.epilog = _EPILOG
    parser.add_argument(
        "pairs", nargs="+", metavar="REPORT CSV", help="report and its filled trials.csv"
    )
    parser.add_argument("--plan", metavar="PLAN.json", help="the plan (one REPORT CSV pair only)")
    parser.add_argument("--json", metavar="OUT.json", help="write the results here")
    parser.add_argument(
        "--html", metavar="OUT.html", help="write the HTML report with a real-trials panel"
    )
    parser.add_argument("--alpha", type=float, default=None, help="1 - coverage (default: plan's)")


def _pairs(args: argparse.Namespace) -> list[tuple[Path, Path]]:
    from pytest_pbs.commands.trials import resolve_report

    items = list(args.pairs)
    if len(items) % 2:
        raise PbsInputError(
            f"give REPORT CSV pairs; got {len(items)} argument(s): {' '.join(items)}"
        )
    if args.plan and len(items) > 2:
        raise PbsInputError("--plan applies to one REPORT CSV pair; give each CSV its own plan")
    return [(resolve_report(items[i]), Path(items[i + 1])) for i in range(0, len(items), 2)]


def _plan_path(csv_path: Path, given: str | None) -> Path:
    from pytest_pbs.report.trial_sheet import SHEET_FILES

    path = Path(given) if given else csv_path.with_name(SHEET_FILES["plan"])
    if not path.is_file():
        raise PbsInputError(
            f"{path}: plan not found beside {csv_path} (the trials.plan.json 'pytest-pbs trials' "
            "wrote); pass --plan PLAN.json"
        )
    return path


def _analyse(
    report_path: Path, csv_path: Path, plan_arg: str | None, alpha: float | None
) -> tuple[ReportJson, RealAnalysis]:
    from pytest_pbs.core.real_analysis import analyse
    from pytest_pbs.core.real_trials import check_plan_matches, read_outcomes, read_plan
    from pytest_pbs.report.json_report import read_report

    if not csv_path.is_file():
        raise PbsInputError(f"{csv_path}: file not found")
    report = read_report(report_path)
    plan_path = _plan_path(csv_path, plan_arg)
    plan = read_plan(plan_path)
    check_plan_matches(plan, report, str(plan_path))
    outcomes = read_outcomes(csv_path, plan)
    if alpha is not None and not 0 < alpha < 1:
        raise PbsInputError(f"--alpha {alpha}: must be in (0, 1)")
    return report, analyse(plan, outcomes, report, alpha)


def _write_html(out: Path, report_path: Path, report: ReportJson, analysis: RealAnalysis) -> Path:
    from pytest_pbs.commands.report import sibling_log
    from pytest_pbs.core.records import read_rollout_log
    from pytest_pbs.report.html import write_html_report
    from pytest_pbs.report.real_panel import panel_html
    from pytest_pbs.results.emit import read_top_view

    log = sibling_log(report_path)
    records = read_rollout_log(log)[1] if log is not None else None
    return write_html_report(
        report,
        out,
        rollouts=records,
        scene=read_top_view(report, report_path),
        title_meta={"policy": report.get("policy"), "scene": report.get("scene")},
        log_name=log.name if log is not None else None,
        side_panel=panel_html(analysis),
    )


def run(args: argparse.Namespace) -> int:
    """Analyse the real outcomes; 0 on success (whatever the verdict)."""
    from pytest_pbs.core.files import validate_document, write_json_document
    from pytest_pbs.core.real_analysis import across
    from pytest_pbs.report.real_panel import text_summary

    pairs = _pairs(args)
    inputs = [(f"argument {p}", p) for pair in pairs for p in pair]
    refuse_output_onto_input(inputs, [("--json", args.json), ("--html", args.html)])
    results = [_analyse(r, c, args.plan, args.alpha) for r, c in pairs]
    report, analysis = results[0]
    print(text_summary(analysis))
    document = analysis.to_json()
    if len(results) > 1:
        # a report without rollouts (fr null) raises TypeError here, as it always has
        rates = [float(r["fr"]) for r, _ in results]  # type: ignore[arg-type]
        agreement = across(rates, [a for _, a in results])
        document["across"] = agreement
        print(
            f"  across {agreement['n']} reports: Pearson r = {agreement['pearson_r']}, "
            f"MMRV = {agreement['mmrv']}"
        )
    try:
        if args.json:
            validate_document(document, "real-results", args.json)
            print(f"pytest-pbs real: wrote {write_json_document(args.json, document)}")
        if args.html:
            written = _write_html(Path(args.html), pairs[0][0], report, analysis)
            print(f"pytest-pbs real: wrote {written}")
    except OSError as exc:
        raise PbsInputError(f"cannot write the output ({exc})") from None
    return 0
