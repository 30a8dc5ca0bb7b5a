"""Validators of one option value: ``parse(value, where, name) -> value``.

Every validator takes the raw value (a string from the command line or an ini file, a number
from a TOML config or a marker argument), the place it came from and the option's name, and
raises :class:`~pytest_pbs.errors.PbsInputError` naming all three when the value is invalid:
"invalid grid '0' from marker argument grid= of test_x: must be an integer >= 1".
"""

from __future__ import annotations

import math
import secrets

from pytest_pbs.core.stats.selection import SelectionRule
from pytest_pbs.errors import PbsInputError

__all__ = [
    "bounded_rate",
    "early_stop",
    "finite_float",
    "nonnegative_float",
    "nonnegative_int",
    "positive_int",
    "positive_seconds",
    "probability",
    "seed",
    "selection",
    "strategy",
    "text",
]


def _integer(value: object, where: str, name: str, least: int) -> int:
    problem = f"invalid {name} {value!r} from {where}: must be an integer >= {least}"
    if isinstance(value, bool):
        raise PbsInputError(problem)
    try:
        number = int(str(value).strip()) if not isinstance(value, int) else value
    except ValueError:
        raise PbsInputError(problem) from None
    if number < least:
        raise PbsInputError(problem)
    return number


def positive_int(value: object, where: str, name: str) -> int:
    """An integer >= 1."""
    return _integer(value, where, name, 1)


def nonnegative_int(value: object, where: str, name: str) -> int:
    """An integer >= 0."""
    return _integer(value, where, name, 0)


def finite_float(value: object, where: str, name: str) -> float:
    """A finite number."""
    if isinstance(value, bool):
        raise PbsInputError(f"invalid {name} {value!r} from {where}: must be a number")
    try:
        number = float(str(value).strip()) if not isinstance(value, (int, float)) else float(value)
    except ValueError:
        raise PbsInputError(f"invalid {name} {value!r} from {where}: must be a number") from None
    if not math.isfinite(number):
        raise PbsInputError(f"invalid {name} {value!r} from {where}: must be a finite number")
    return number


def probability(value: object, where: str, name: str) -> float:
    """A number strictly between 0 and 1."""
    number = finite_float(value, where, name)
    if not 0.0 < number < 1.0:
        raise PbsInputError(
            f"invalid {name} {value!r} from {where}: must lie strictly between 0 and 1"
        )
    return number


def nonnegative_float(value: object, where: str, name: str) -> float:
    """A number >= 0."""
    number = finite_float(value, where, name)
    if number < 0:
        raise PbsInputError(f"invalid {name} {value!r} from {where}: must be >= 0")
    return number


def bounded_rate(value: object, where: str, name: str) -> float:
    """A rate in [0, 1]."""
    number = finite_float(value, where, name)
    if not 0.0 <= number <= 1.0:
        raise PbsInputError(f"invalid {name} {value!r} from {where}: must lie in [0, 1]")
    return number


def positive_seconds(value: object, where: str, name: str) -> float:
    """A number of seconds > 0."""
    number = finite_float(value, where, name)
    if number <= 0:
        raise PbsInputError(f"invalid {name} {value!r} from {where}: must be > 0 seconds")
    return number


def seed(value: object, where: str, name: str) -> int:
    """An integer >= 0, or ``random`` (a fresh 32-bit draw)."""
    if is_random(value):
        return secrets.randbits(32)
    return nonnegative_int(value, where, name)


def is_random(value: object) -> bool:
    """Whether a raw seed value asks for a random seed (``random``, any case)."""
    return isinstance(value, str) and value.strip().lower() == "random"


def early_stop(value: object, where: str, name: str) -> int:
    """``off`` / ``0`` -> 0, ``on`` (a bare flag) -> the default stages, or a stage count >= 2."""
    from pytest_pbs.core.stats.sequential import DEFAULT_STAGES

    if isinstance(value, bool):
        return DEFAULT_STAGES if value else 0
    lowered = str(value).strip().lower()
    if lowered in ("off", "no", "false", "0"):
        return 0
    if lowered in ("on", "yes", "true"):
        return DEFAULT_STAGES
    try:
        number = int(lowered)
    except ValueError:
        number = -1
    if number < 2:
        raise PbsInputError(
            f"invalid {name} {value!r} from {where}: must be on, off or a number of stages >= 2"
        )
    return number


def selection(value: object, where: str, name: str) -> SelectionRule:
    """A cell selection rule (``significant``, ``mixture``, ``kneedle``, ``top:M``, ``subset``,
    ``margin:D``)."""
    return SelectionRule.parse(value, where)


def strategy(value: object, where: str, name: str) -> str:
    """The name of a registered search strategy."""
    from pytest_pbs.core.search import get_strategy

    return get_strategy(str(value), where).name


def text(value: object, where: str, name: str) -> str:
    """The value as text (a path, a name, an address)."""
    return str(value)
