"""What the controller prints and hands to JUnit XML at the session end.

:func:`write_summary` is the "positional blind spots" section of the terminal summary (each
test's table, the files written, warnings, and the session's gate line);
:func:`add_junit_properties` puts every verdict, FR, scan p and cell LLR into the JUnit XML's
test-suite properties; :func:`reproduce_command` is the invocation with its seed explicit.
"""

from __future__ import annotations

import shlex
from collections.abc import Sequence

import pytest

from pytest_pbs.results.session import PbsSession, PbsTestResult

__all__ = ["add_junit_properties", "gate_line", "reproduce_command", "write_summary"]


def reproduce_command(config: pytest.Config, seed: int) -> str:
    """The invocation with its seed made explicit (every other option kept as given)."""
    kept: list[str] = []
    skip = False
    for arg in config.invocation_params.args:
        if skip:
            skip = False
            continue
        if arg == "--pbs-seed":
            skip = True
            continue
        if arg.startswith("--pbs-seed="):
            continue
        kept.append(arg)
    return "pytest " + " ".join(shlex.quote(a) for a in [*kept, f"--pbs-seed={seed}"])


def add_junit_properties(config: pytest.Config, results: Sequence[PbsTestResult]) -> None:
    """Per pbs test: verdict, FR, scan p and every cell's LLR as JUnit suite properties."""
    junit = next(
        (
            p
            for p in config.pluginmanager.get_plugins()
            if callable(getattr(p, "add_global_property", None))
        ),
        None,
    )
    if junit is None:
        return
    for done in results:
        result = done.evaluation
        key, analysis, verdict = result.key, result.analysis, result.verdict
        junit.add_global_property(f"pbs[{key}].verdict", "PASS" if verdict.passed else "FAIL")
        junit.add_global_property(f"pbs[{key}].reasons", "; ".join(verdict.reasons))
        junit.add_global_property(f"pbs[{key}].fr", analysis.fr)
        junit.add_global_property(f"pbs[{key}].scan_p", analysis.scan_p)
        junit.add_global_property(f"pbs[{key}].region_llr", analysis.region_llr)
        for cell in analysis.cells:
            junit.add_global_property(
                f"pbs[{key}].r{cell.row}c{cell.col}",
                f"n={cell.n} failures={cell.failures} llr={cell.llr:.4f}",
            )


def _write_test(
    reporter: pytest.TerminalReporter, config: pytest.Config, done: PbsTestResult
) -> None:
    """One pbs test's table, leaf regions, notes and files."""
    from pytest_pbs.report.terminal import early_stop_line, format_summary, leaf_region_lines

    result = done.evaluation
    text = format_summary(
        result.key,
        result.analysis,
        result.verdict,
        reproduce_command(config, result.settings.seed),
        gate=result.report.get("baseline"),
        control=result.control,
    )
    for line in [*text.splitlines(), *leaf_region_lines(result.report)]:
        reporter.write_line(line)
    if result.stage_note:
        reporter.write_line(f"  {result.stage_note}", yellow=True)
    early = result.report.get("early_stop")
    if early:
        reporter.write_line(f"  {early_stop_line(early)}", bold=True)
    for path in done.files:
        reporter.write_line(f"  wrote {path}")


def write_summary(
    reporter: pytest.TerminalReporter,
    config: pytest.Config,
    session: PbsSession,
    saved_id: str | None,
) -> None:
    """The "positional blind spots" section of the terminal summary (its gate verdict comes
    last, after pytest's own summary line: :func:`gate_line`)."""
    if not session.results and not session.usage_errors and not session.write_errors:
        return
    reporter.write_sep("=", "positional blind spots")
    for error in [*session.usage_errors, *session.write_errors]:
        reporter.write_line(error, red=True)
    for done in session.results:
        _write_test(reporter, config, done)
    if session.factor_results:
        from pytest_pbs.report.factors import factor_summary_lines

    for factor in session.factor_results:
        for line in factor_summary_lines(factor.document):
            reporter.write_line(line)
        for path in factor.files:
            reporter.write_line(f"  wrote {path}")
        for warning in factor.warnings:
            reporter.write_line(warning, yellow=True)
    for warning in session.warnings:
        reporter.write_line(warning, yellow=True)
    if session.index is not None:
        reporter.write_line(f"  wrote {session.index}")
    if saved_id:
        reporter.write_line(f"pytest-pbs: saved this run as {saved_id}")


def gate_line(session: PbsSession, exit_code: int) -> tuple[str, bool] | None:
    """The session's gate verdict, and whether it failed (None: no pbs test was evaluated)."""
    failed = [r for r in session.results if not r.evaluation.verdict.passed]
    if failed:
        return (
            f"pytest-pbs: {len(failed)} of {len(session.results)} pbs test(s) FAILED the gate "
            f"(exit code {exit_code})",
            True,
        )
    if session.results:
        return f"pytest-pbs: {len(session.results)} pbs test(s) passed the gate", False
    return None
