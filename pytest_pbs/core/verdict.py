"""Threshold checks on an analysis: each returns a message or None, all are gathered."""

from __future__ import annotations

from dataclasses import dataclass

from pytest_pbs.core.analysis import Analysis


@dataclass(frozen=True)
class Thresholds:
    """What makes a PBS run fail.

    Attributes
    ----------
    alpha : float
        Fail when the scan p-value is ``<= alpha`` (a significant blind spot).
    max_fr : float or None
        Fail when the overall failure rate exceeds it.
    max_llr : float or None
        Fail when the region LLR exceeds it.
    """

    alpha: float = 0.05
    max_fr: float | None = None
    max_llr: float | None = None


@dataclass(frozen=True)
class Verdict:
    """Outcome of the threshold checks.

    Attributes
    ----------
    passed : bool
        True when no check fired.
    reasons : tuple of str
        One message per check that fired, naming field, value and threshold.
    """

    passed: bool
    reasons: tuple[str, ...]


def check_scan(analysis: Analysis, alpha: float) -> str | None:
    """A significant blind spot: scan p-value at or below alpha."""
    p = analysis.scan_p
    if p is not None and p <= alpha:
        return f"significant blind spot: scan p = {p:.4g} <= alpha = {alpha:g}"
    return None


def check_fr(analysis: Analysis, max_fr: float | None) -> str | None:
    """Overall failure rate above ``max_fr``."""
    if max_fr is not None and analysis.fr is not None and analysis.fr > max_fr:
        return f"failure rate FR = {analysis.fr:.4f} > max_fr = {max_fr:g}"
    return None


def check_region_llr(analysis: Analysis, max_llr: float | None) -> str | None:
    """Region LLR above ``max_llr``."""
    if max_llr is not None and analysis.region_llr > max_llr:
        return f"region LLR = {analysis.region_llr:.3f} > max_llr = {max_llr:g}"
    return None


def evaluate(analysis: Analysis, thresholds: Thresholds) -> Verdict:
    """Run every check and gather the reasons."""
    reasons = [
        message
        for message in (
            check_scan(analysis, thresholds.alpha),
            check_fr(analysis, thresholds.max_fr),
            check_region_llr(analysis, thresholds.max_llr),
        )
        if message is not None
    ]
    return Verdict(passed=not reasons, reasons=tuple(reasons))


def check_error_rate(n_errors: int, n_rollouts: int, max_error_rate: float | None) -> str | None:
    """More than ``max_error_rate`` of the rollouts ended in an error: the set-up is broken.

    Parameters
    ----------
    n_errors
        Error outcomes (policy or simulator exceptions, timeouts, crashed workers).
    n_rollouts
        Rollouts with an outcome (errors not included).
    max_error_rate
        Largest share of errors ``n_errors / (n_rollouts + n_errors)`` that passes (None: off).
    """
    total = n_errors + n_rollouts
    if max_error_rate is None or total == 0:
        return None
    rate = n_errors / total
    if rate > max_error_rate:
        return (
            f"error rate {rate:.4f} ({n_errors} of {total} rollouts ended in an error) > "
            f"max_error_rate = {max_error_rate:g}: the set-up is broken (see the report's "
            "errors), so no blind-spot verdict is given"
        )
    return None
