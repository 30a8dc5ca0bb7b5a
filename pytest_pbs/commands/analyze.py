"""``pytest-pbs analyze``: a rollout log in, a report out (``docs/method.md``, section 6)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pytest_pbs.commands import refuse_output_onto_input, write_json_option
from pytest_pbs.core.analysis import Analysis, analyze
from pytest_pbs.core.documents import LeafFieldsJson, ReportJson, ReportMetaJson
from pytest_pbs.core.records import LogHeader, RolloutRecord, deduplicated, read_rollout_log
from pytest_pbs.core.stats.selection import check_permutations
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import OPTIONS, parse_option
from pytest_pbs.report.json_report import report_dict
from pytest_pbs.report.terminal import format_summary

HELP = "analyse a JSON Lines rollout log and write a report JSON"

_EPILOG = """\
Negative bounds: use the --workspace=XMIN,XMAX,YMIN,YMAX form (e.g. --workspace=-0.3,0.3,-0.2,0.2),
since argparse reads a separate '-0.3' as a flag. Without --workspace, the log's header
workspace is used, else the bounding box of the points. Settings not given default to the
log header's (so a log written by the plugin reproduces its report), then to the plugin's
defaults.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.epilog = _EPILOG
    parser.add_argument("log", metavar="ROLLOUTS.jsonl", help="rollout log, one JSON object a line")
    add_setting_arguments(parser)
    parser.add_argument("--json", metavar="OUT", help="write the report JSON here")
    parser.add_argument("--quiet", action="store_true", help="do not print the summary")


def add_setting_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``--workspace`` and the analysis settings (shared with ``pytest-pbs report``)."""
    parser.add_argument(
        "--workspace",
        metavar="XMIN,XMAX,YMIN,YMAX",
        help="workspace bounds (use the = form for negative values)",
    )
    for spec in OPTIONS:
        if spec.cli:
            parser.add_argument(spec.cli_flag, dest=spec.name, metavar=spec.metavar, help=spec.help)


def read_log(path: str | Path) -> tuple[LogHeader | None, list[RolloutRecord]]:
    """The log's header and the records of its distractor arm, each rollout once.

    The rollouts of ``--pbs-control``'s control arm (``"arm": "control"``: its error outcomes,
    listed in the log) are left out; a rollout repeated in the log (same cell, k and seed) is
    counted once, with a warning on stderr.

    Raises
    ------
    PbsInputError
        As :func:`~pytest_pbs.core.records.read_rollout_log`, and for a repeated rollout with
        different outcomes (:func:`~pytest_pbs.core.records.deduplicated`).
    """
    header, records = read_rollout_log(path)
    records = [r for r in records if r.extra.get("arm") != "control"]
    if not records:
        raise PbsInputError(f"{path}: the rollout log holds no rollout of the distractor arm")
    records, dropped = deduplicated(records, str(path))
    if dropped:
        print(
            f"pytest-pbs: warning: {path}: {dropped} repeated rollout(s) (same cell, k and seed "
            f"as an earlier line) counted once; {len(records)} rollouts analysed",
            file=sys.stderr,
        )
    return header, records


def analyze_log(
    args: argparse.Namespace,
) -> tuple[ReportJson, Analysis, LogHeader | None, list[RolloutRecord]]:
    """Analyse the rollout log ``args.log`` with the settings of ``args`` or the log's header.

    Parameters
    ----------
    args
        Parsed arguments of :func:`add_setting_arguments` plus ``log``.

    Returns
    -------
    tuple
        ``(report dict, analysis, header, records)``.
    """
    header, records = read_log(args.log)
    header_meta = dict(header.meta) if header is not None else {}

    def setting(name: str) -> object:
        given = getattr(args, name, None)
        if given is not None:
            return parse_option(name, given, f"--{name.replace('_', '-')}")
        if header is not None and name == "grid" and header.grid is not None:
            return header.grid
        if header is not None and name == "seed" and header.seed is not None:
            return header.seed
        if name in header_meta and header_meta[name] is not None:
            return parse_option(name, header_meta[name], f"{args.log} header field {name!r}")
        spec = next(s for s in OPTIONS if s.name == name)
        return spec.default

    workspace = _workspace(args, header, records)
    grid = Grid(workspace, int(setting("grid")))  # type: ignore[call-overload]
    seed = int(setting("seed"))  # type: ignore[call-overload]
    permutations = int(setting("permutations"))  # type: ignore[call-overload]
    alpha = float(setting("alpha"))  # type: ignore[arg-type]
    refused = check_permutations(permutations, alpha)
    if refused is not None:
        raise PbsInputError(f"--permutations / --alpha (or the log header): {refused}")
    analysis = analyze(
        records,
        grid,
        select=setting("select"),  # type: ignore[arg-type]
        max_window=int(setting("max_window")),  # type: ignore[call-overload]
        alpha=alpha,
        permutations=permutations,
        seed=seed,
    )
    meta: ReportMetaJson = {"source": str(args.log)}
    if "test" in header_meta:
        meta["test"] = header_meta["test"]
    report = report_dict(analysis, meta=meta)
    if header_meta.get("strategy") == "refine" and records:
        _check_stages(records, args.log)
        k = int(setting("k"))  # type: ignore[call-overload]
        window = int(setting("max_window"))  # type: ignore[call-overload]
        report = {**report, **_leaf_fields(records, grid, k, seed, (window, permutations, alpha))}
    return report, analysis, header, records


def _workspace(
    args: argparse.Namespace, header: LogHeader | None, records: list[RolloutRecord]
) -> Workspace:
    """``--workspace``, else the log header's, else the points' bounding box; warns about
    rollouts outside it."""
    if args.workspace is not None:
        workspace = Workspace.from_sequence(args.workspace, where="--workspace")
    elif header is not None and header.workspace is not None:
        workspace = header.workspace
    else:
        xs = [r.x for r in records]
        ys = [r.y for r in records]
        try:
            workspace = Workspace(min(xs), max(xs), min(ys), max(ys))
        except PbsInputError:
            raise PbsInputError(
                f"{args.log}: the points' bounding box is degenerate; pass --workspace=..."
            ) from None
    outside = [(i, r) for i, r in enumerate(records) if not workspace.contains(r.x, r.y)]
    if outside:
        index, record = outside[0]
        print(
            f"pytest-pbs analyze: warning: {len(outside)} rollout(s) lie outside the workspace "
            f"{list(workspace.as_tuple())} (e.g. line-order rollout {index + 1} at "
            f"({record.x}, {record.y})); they are counted in the nearest edge cell",
            file=sys.stderr,
        )
    return workspace


def _check_stages(records: list[RolloutRecord], source: str) -> None:
    """Refuse a refine log whose ``stage`` fields are not integers >= 0."""
    for number, record in enumerate(records, start=1):
        stage = record.extra.get("stage", 0)
        if isinstance(stage, bool) or not isinstance(stage, int) or stage < 0:
            raise PbsInputError(
                f"{source}: rollout {number} has stage {stage!r}; a refine log's stage must be "
                "an integer >= 0 (0 for the uniform first stage), as pytest-pbs writes it"
            )


def _leaf_fields(
    records: list[RolloutRecord], grid: Grid, k: int, seed: int, scan: tuple[int, int, float]
) -> LeafFieldsJson:
    """A refine log's mixed-resolution fields, replayed from its records' stages.

    The splits depend only on cells with rollouts, so the replay needs no feasibility test.
    """
    import numpy as np

    from pytest_pbs.core.analysis import permutation_rng
    from pytest_pbs.core.leaves import leaves_report
    from pytest_pbs.core.search.refine import RefineStrategy

    selection = RefineStrategy().select_records(
        grid,
        grid.n * grid.n * k,
        records,
        seed,
        np.ones((grid.n, grid.n), dtype=bool),
        permutation_rng(seed),
        max_window=scan[0],
        permutations=scan[1],
        alpha=scan[2],
    )
    return leaves_report(selection, grid)


def run(args: argparse.Namespace) -> int:
    """Run the analysis; 0 on success (whatever was found)."""
    refuse_output_onto_input([("ROLLOUTS.jsonl", args.log)], [("--json", args.json)])
    report, analysis, _, _ = analyze_log(args)
    if args.json:
        write_json_option("--json", args.json, report, "the report")
    if not args.quiet:
        print(format_summary(str(args.log), analysis))
        if args.json:
            print(f"  report written to {args.json}")
    return 0
