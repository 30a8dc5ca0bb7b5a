"""Multiple testing: Holm, Benjamini-Hochberg, Holm's rejection levels, Tarone's family."""

from __future__ import annotations

from collections.abc import Sequence

from pytest_pbs.errors import PbsInputError

#: Corrections :func:`adjust` knows.
CORRECTIONS = ("holm", "bh")


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm step-down adjusted p-values (family-wise error control)."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i])
    adjusted = [1.0] * m
    running = 0.0
    for rank, index in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[index]))
        adjusted[index] = running
    return adjusted


def benjamini_hochberg(p_values: Sequence[float]) -> list[float]:
    """Benjamini-Hochberg step-up adjusted p-values (false discovery rate control)."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i], reverse=True)
    adjusted = [1.0] * m
    running = 1.0
    for position, index in enumerate(order):
        rank = m - position
        running = min(running, m * p_values[index] / rank)
        adjusted[index] = min(1.0, running)
    return adjusted


def adjust(p_values: Sequence[float], correction: str) -> list[float]:
    """``holm`` or ``bh`` (Benjamini-Hochberg) adjusted p-values."""
    if correction == "holm":
        return holm(p_values)
    if correction == "bh":
        return benjamini_hochberg(p_values)
    raise PbsInputError(f"invalid correction {correction!r}: use holm or bh")


def tarone_family(min_p: Sequence[float], alpha: float) -> list[bool]:
    """Tarone's restriction: the hypotheses whose smallest attainable p-value is
    ``<= alpha / k`` for the smallest ``k`` with at most ``k`` such hypotheses.

    The smallest attainable p-value depends only on what the tests condition on (the
    discordant pairs, the margins), so restricting the family by it keeps the family-wise
    error of the correction applied to the family.
    """
    total = len(min_p)
    for k in range(1, total + 1):
        family = [value <= alpha / k for value in min_p]
        if sum(family) <= k:
            return family
    return [False] * total


def holm_levels(p_values: Sequence[float], alpha: float) -> list[float | None]:
    """The level at which Holm rejects each hypothesis, ``None`` for those not rejected."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i])
    levels: list[float | None] = [None] * m
    for rank, index in enumerate(order):
        level = alpha / (m - rank)
        if p_values[index] > level:
            break
        levels[index] = level
    return levels
