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


def check_conclusive(analysis: Analysis) -> str | None:
    """Why the run cannot show a positional blind spot (the policy fails or succeeds almost
    everywhere), or ``None``. Not a failure: a passing run is labelled inconclusive."""
    power = analysis.power
    if analysis.n_rollouts == 0:
        return "no rollout with an outcome: nothing to conclude"
    if power is not None and power.status == "inconclusive":
        return power.reason
    return None


def check_power(analysis: Analysis) -> str | None:
    """Why a passing run could have missed a +0.25 2x2 blind spot, or ``None``."""
    power = analysis.power
    if power is not None and power.status == "underpowered":
        return power.reason
    return None


def power_line(analysis: Analysis) -> str | None:
    """The smallest rises the run could detect with 80% power, in words; ``None`` without."""
    power = analysis.power
    if power is None:
        return None

    def rise(value: float | None) -> str:
        return "none possible" if value is None else f"+{value:.2f}"

    return (
        f"power: at FR {power.fr:.2f} and {power.rollouts_per_cell:.0f} rollouts per cell, the "
        f"smallest rise seen with {100 * power.power:.0f}% power is {rise(power.rise_1cell)} "
        f"for a 1-cell and {rise(power.rise_2x2)} for a 2x2 blind spot"
    )


def verdict_label(analysis: Analysis, verdict: Verdict) -> str:
    """``FAIL``, ``PASS``, ``PASS (underpowered: ...)`` or ``INCONCLUSIVE (...)``."""
    if not verdict.passed:
        return "FAIL"
    inconclusive = check_conclusive(analysis)
    if inconclusive is not None:
        return f"INCONCLUSIVE ({inconclusive})"
    weak = check_power(analysis)
    if weak is not None:
        return f"PASS (underpowered: {weak})"
    return "PASS"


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
