"""``pytest-pbs compare A B``: before/after per cell and per region; exit 1 on a regression."""

from __future__ import annotations

import argparse
from pathlib import Path

from pytest_pbs.core.defaults import DEFAULT_STORE
from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.gate import FailExpression, RunSummary, compare_cells, gate_against_baseline
from pytest_pbs.core.stats.multiple_testing import CORRECTIONS
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import parse_option
from pytest_pbs.report.json_report import read_reports
from pytest_pbs.report.terminal import GATE_LABELS
from pytest_pbs.results.store import RunStore

#: Cells with a raw rise p-value above this are summarised, not listed.
_SHOW_P = 0.1

HELP = "compare two runs (report JSONs or stored run ids); exit 1 on a regression"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument("before", metavar="A", help="report JSON, report directory or stored id")
    parser.add_argument("after", metavar="B", help="report JSON, report directory or stored id")
    parser.add_argument("--alpha", default=None, help="family-wise error level (default 0.05)")
    parser.add_argument(
        "--store", default=DEFAULT_STORE, help=f"store directory (default {DEFAULT_STORE})"
    )
    parser.add_argument(
        "--fail",
        action="append",
        default=[],
        metavar="EXPR",
        help="also fail when a field rose too much, e.g. fr:+0.05 or region_llr:+20%%",
    )
    parser.add_argument("--test", default=None, help="test key to compare (default: all shared)")
    parser.add_argument(
        "--correction",
        choices=CORRECTIONS,
        default="holm",
        help="per-cell multiple-testing correction: holm (family-wise error, default) or bh "
        "(Benjamini-Hochberg, false discovery rate)",
    )


def _load(spec: str, store: Path) -> tuple[dict[str, ReportJson], str]:
    path = Path(spec)
    if path.exists() and not (path.is_file() and path.parent.parent == store):
        return read_reports(path), spec
    stored = RunStore(store).find(spec)
    return stored.tests, f"stored run {stored.id}"


def _fr(value: float | None) -> str:
    return "  -  " if value is None else f"{value:.3f}"


def run(args: argparse.Namespace) -> int:
    """Print the comparison; 1 if B regressed against A, else 0."""
    alpha = 0.05 if args.alpha is None else parse_option("alpha", args.alpha, "--alpha")
    expressions = [FailExpression.parse(text, "--fail") for text in args.fail]
    store = Path(args.store)
    before, before_name = _load(args.before, store)
    after, after_name = _load(args.after, store)
    if args.test:
        keys = [args.test]
    elif len(before) == 1 and len(after) == 1:
        keys = [next(iter(after))]
        before = {keys[0]: next(iter(before.values()))}
    else:
        keys = sorted(set(before) & set(after))
    if not keys:
        raise PbsInputError(f"{before_name} and {after_name} share no pbs test to compare")
    regressed = False
    for key in keys:
        if key not in before or key not in after:
            raise PbsInputError(f"test {key!r} is missing from {before_name} or {after_name}")
        a = RunSummary.from_report(before[key], before_name)
        b = RunSummary.from_report(after[key], after_name)
        print(f"{key}: {before_name} -> {after_name}")
        reasons = _compare_test(a, b, alpha, args.correction)
        reasons += [m for e in expressions if (m := e.fails(before[key], after[key]))]
        if reasons:
            regressed = True
            print("  REGRESSION:")
            for reason in reasons:
                print(f"    - {reason}")
        else:
            print("  no regression")
    return 1 if regressed else 0


def _compare_test(a: RunSummary, b: RunSummary, alpha: float, correction_name: str) -> list[str]:
    """Print one test's cell changes and gate; return the gate's and the cells' reasons."""
    changes = compare_cells(a, b, alpha, correction_name)
    gate = gate_against_baseline(b, a, alpha)
    correction = "Holm" if correction_name == "holm" else "BH"
    print(f"  FR {_fr(a.fr)} -> {_fr(b.fr)}   region LLR {a.region_llr:.3f} -> {b.region_llr:.3f}")
    pairing = (
        "paired (same run seed, rollouts matched by seed)"
        if gate.paired
        else "independent samples (different run seeds or no per-rollout outcomes)"
    )
    print(f"  runs compared as {pairing}")
    testable = sum(c.testable for c in changes)
    shown = [c for c in changes if c.regression or c.p_value <= _SHOW_P]
    test_name = changes[0].test if changes else ""
    print(
        f"  cells whose failure rate rose ({test_name}, p <= {_SHOW_P}; {testable} of "
        f"{len(changes)} cells testable, {correction} over those; "
        f"{len(changes) - len(shown)} others not shown):"
    )
    if shown:
        print(f"  cell    FR before  FR after   p (rise)  p ({correction})")
    for change in shown:
        mark = "  REGRESSION" if change.regression else ""
        adjusted = f"{change.p_adjusted:>8.4g}" if change.testable else "untestable"
        print(
            f"  r{change.row}c{change.col}   {_fr(change.fr_before):>9}  "
            f"{_fr(change.fr_after):>8}   {change.p_value:>8.4g}  {adjusted}{mark}"
        )
    for region in gate.regions:
        cells = " ".join(f"r{r}c{c}" for r, c in region.cells)
        print(f"  {GATE_LABELS.get(region.status, region.status)}: {cells}")
    for note in gate.notes:
        print(f"  note: {note}")
    if gate.global_change is not None:
        change_all = gate.global_change
        print(
            f"  outside the blind spots: FR {_fr(change_all.fr_before)} -> "
            f"{_fr(change_all.fr_after)} ({change_all.test}, Holm p = "
            f"{change_all.p_adjusted:.3g})"
        )
    print(f"  gate tests: {'; '.join(gate.tests)}")
    return list(gate.reasons) + [
        f"cell r{c.row}c{c.col}: failure rose {_fr(c.fr_before)} -> {_fr(c.fr_after)} "
        f"({c.test}, {'Holm' if c.correction == 'holm' else 'BH'} p = {c.p_adjusted:.3g})"
        for c in changes
        if c.regression
    ]
