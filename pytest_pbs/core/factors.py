"""Factor axes crossed with the grid: specs, level combinations and their seeds.

A pbs test may cross its grid with factors (``@pytest.mark.pbs(..., factors={...})``): each
factor is either *categorical* (a list of levels, e.g. ``["orange_cube", "green_cylinder"]``)
or *continuous* (``(lo, hi, levels)``: ``levels`` evenly spaced values from ``lo`` to ``hi``,
e.g. ``(-15, 15, 3)`` -> ``-15, 0, 15``). Every (cell, level combination) is one test item.

Seeds: a level combination's positions and rollout seeds come from the *level seed*
``SeedSequence([run seed, FACTOR_TAG, i_1, ..., i_F]).generate_state(1)`` (``i_f`` the index of
factor ``f``'s level), used where a test without factors uses the run seed. So positions and
seeds are a pure function of (run seed, levels, cell, k), each level combination draws its own,
independent positions, and a test without factors keeps its seeds exactly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import product
from typing import TypedDict, TypeGuard

import numpy as np

from pytest_pbs.errors import PbsInputError

__all__ = [
    "FACTOR_TAG",
    "FactorSpec",
    "FactorSpecJson",
    "Level",
    "Levels",
    "escaped_id",
    "level_combinations",
    "level_id",
    "level_seed",
    "parse_factors",
]

#: Entropy word that marks a level seed apart from every ``(run seed, row, col, k)`` draw.
FACTOR_TAG = 0x50425346  # "PBSF"
#: Most levels one factor may have, and most level combinations a test may cross with its grid.
MAX_LEVELS = 50
MAX_COMBINATIONS = 200

#: One level of a factor: a JSON scalar (continuous factors' levels are floats).
Level = str | int | float | bool
#: One level combination: factor name -> level value.
Levels = Mapping[str, Level]


class FactorSpecJson(TypedDict):
    """:meth:`FactorSpec.to_json`: how a factor travels in settings and reports."""

    name: str
    kind: str
    levels: list[Level]


_NAME_OK = "letters, digits and underscores, not starting with a digit"


@dataclass(frozen=True)
class FactorSpec:
    """One factor axis of a pbs test.

    Attributes
    ----------
    name : str
        Keyword the scene factory and ``pbs_cell.factors`` know it by (an identifier).
    kind : str
        ``"categorical"`` or ``"continuous"``.
    levels : tuple
        Its levels in order: strings / numbers / booleans (categorical) or floats (continuous).
    """

    name: str
    kind: str
    levels: tuple[Level, ...]

    def to_json(self) -> FactorSpecJson:
        """``{"name", "kind", "levels"}``."""
        return {"name": self.name, "kind": self.kind, "levels": list(self.levels)}

    @classmethod
    def from_json(cls, obj: FactorSpecJson) -> FactorSpec:
        """Inverse of :meth:`to_json`."""
        return cls(str(obj["name"]), str(obj["kind"]), tuple(obj["levels"]))

    def index(self, value: Level) -> int:
        """Index of level ``value`` (continuous levels match within 1e-9)."""
        for i, level in enumerate(self.levels):
            if level == value or (
                self.kind == "continuous"
                and not isinstance(value, str)
                and math.isclose(float(level), value, abs_tol=1e-9)
            ):
                return i
        raise PbsInputError(f"{value!r} is not a level of factor {self.name!r}: {self.levels}")


def _number(value: object) -> TypeGuard[int | float | np.integer | np.floating]:
    return (
        isinstance(value, (int, float, np.integer, np.floating))
        and not isinstance(value, (bool, np.bool_))
        and math.isfinite(float(value))
    )


def _categorical(name: str, raw: Sequence[object], where: str) -> FactorSpec:
    levels: list[Level] = []
    for value in raw:
        if isinstance(value, np.generic):
            value = value.item()
        if not isinstance(value, (str, int, float, bool)) or (
            isinstance(value, float) and not math.isfinite(value)
        ):
            raise PbsInputError(
                f"level {value!r} of factor {name!r} ({where}) is not a string, number or bool; "
                "categorical levels must be JSON scalars so reports and item ids can name them"
            )
        if isinstance(value, str) and not value.strip():
            raise PbsInputError(f"factor {name!r} ({where}) has an empty level {value!r}")
        if value in levels:
            raise PbsInputError(f"factor {name!r} ({where}) lists level {value!r} twice")
        levels.append(value)
    if len(levels) < 2:
        raise PbsInputError(
            f"factor {name!r} ({where}) has {len(levels)} level(s) {levels!r}: a factor needs at "
            "least 2 levels to compare (fix one value in the scene factory instead)"
        )
    return FactorSpec(name, "categorical", tuple(levels))


def _continuous(name: str, raw: tuple[object, ...], where: str) -> FactorSpec:
    lo, hi, count = raw
    if not _number(lo):
        raise _not_a_bound(name, where, "lo", lo)
    if not _number(hi):
        raise _not_a_bound(name, where, "hi", hi)
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 2:
        raise PbsInputError(
            f"factor {name!r} ({where}): levels {count!r} of (lo, hi, levels) must be an integer "
            ">= 2"
        )
    if not float(lo) < float(hi):
        raise PbsInputError(
            f"factor {name!r} ({where}): lo {lo!r} must be below hi {hi!r} in (lo, hi, levels)"
        )
    if count > MAX_LEVELS:
        raise PbsInputError(
            f"factor {name!r} ({where}): {count} levels is above the limit of {MAX_LEVELS}"
        )
    values = np.linspace(float(lo), float(hi), int(count))
    return FactorSpec(name, "continuous", tuple(round(float(v), 12) for v in values))


def _not_a_bound(name: str, where: str, label: str, value: object) -> PbsInputError:
    return PbsInputError(
        f"factor {name!r} ({where}): {label} {value!r} of (lo, hi, levels) is not a finite number"
    )


def parse_factors(raw: object, where: str) -> tuple[FactorSpec, ...]:
    """Validate the marker's ``factors=`` mapping.

    Parameters
    ----------
    raw
        ``{name: [level, ...]}`` (categorical) or ``{name: (lo, hi, levels)}`` (continuous,
        a tuple of three numbers); ``None`` or ``{}``: no factors.
    where
        Named in errors, e.g. ``"marker argument factors= of test_x"``.

    Returns
    -------
    tuple of FactorSpec
        In the mapping's order.

    Raises
    ------
    PbsInputError
        Naming the bad factor and value.
    """
    if raw is None:
        return ()
    if not isinstance(raw, Mapping):
        raise PbsInputError(
            f"{where} must be a dict {{name: [levels] or (lo, hi, levels)}}, got {raw!r}"
        )
    specs: list[FactorSpec] = []
    for name, value in raw.items():
        if not isinstance(name, str) or not name.isidentifier():
            raise PbsInputError(
                f"factor name {name!r} ({where}) must be an identifier ({_NAME_OK}): it becomes a "
                "keyword argument of the scene factory"
            )
        if name in ("row", "col", "k", "x", "y", "seed"):
            raise PbsInputError(f"factor name {name!r} ({where}) is reserved for the grid")
        if isinstance(value, tuple) and len(value) == 3 and all(_number(v) for v in value[:2]):
            specs.append(_continuous(name, value, where))
        elif isinstance(value, (list, tuple)):
            specs.append(_categorical(name, value, where))
        else:
            raise PbsInputError(
                f"factor {name!r} ({where}) is {value!r}: give a list of levels (categorical) or "
                "a tuple (lo, hi, levels) (continuous, e.g. (-15, 15, 3))"
            )
    combinations = math.prod(len(s.levels) for s in specs)
    if combinations > MAX_COMBINATIONS:
        raise PbsInputError(
            f"{where} crosses {combinations} level combinations with the grid, above the limit "
            f"of {MAX_COMBINATIONS}; use fewer levels"
        )
    return tuple(specs)


def level_combinations(specs: Sequence[FactorSpec]) -> list[dict[str, Level]]:
    """Every level combination, the first factor varying slowest (``[{}]`` without factors)."""
    names = [s.name for s in specs]
    return [dict(zip(names, values, strict=True)) for values in product(*(s.levels for s in specs))]


def _level_text(value: object) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def level_id(levels: Levels) -> str:
    """The item-id part of a level combination: ``distractor=red_mug-camera_yaw=-15``."""
    return "-".join(f"{name}={_level_text(value)}" for name, value in levels.items())


#: Control characters as pytest writes them in ids (``\\t``, ``\\x1b``, ...).
_NON_PRINTABLE = {i: f"\\x{i:02x}" for i in range(128) if i not in range(32, 127)}
_NON_PRINTABLE.update({ord("\t"): "\\t", ord("\r"): "\\r", ord("\n"): "\\n"})


def escaped_id(text: str) -> str:
    """``text`` as pytest writes it in an item id by default: ``tasse_ü`` -> ``tasse_\\xfc``.

    pytest escapes every parametrize id (unless its ini option
    ``disable_test_id_escaping_and_forfeit_all_rights_to_community_support`` is set): non-ASCII
    characters become ``\\x..``, ``\\u....`` or ``\\U........``, a backslash is doubled and
    control characters are escaped. A level id compared with an item's id must be compared in
    this form, or a level with such characters never matches its own item.
    """
    return text.encode("unicode_escape").decode("ascii").translate(_NON_PRINTABLE)


def level_indices(specs: Sequence[FactorSpec], levels: Levels) -> tuple[int, ...]:
    """Index of each factor's level in ``levels`` (in the specs' order)."""
    return tuple(spec.index(levels[spec.name]) for spec in specs)


def level_seed(run_seed: int, indices: Sequence[int]) -> int:
    """The seed a level combination draws its positions and rollout seeds from.

    Parameters
    ----------
    run_seed
        Seed of the run.
    indices
        Level index of each factor; empty: ``run_seed`` itself (a test without factors).
    """
    if not indices:
        return int(run_seed)
    seq = np.random.SeedSequence([int(run_seed), FACTOR_TAG, *map(int, indices)])
    return int(seq.generate_state(1, dtype=np.uint32)[0])
