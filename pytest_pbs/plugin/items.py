"""The items of a pbs test (one per grid cell) and the one grammar of their ids.

The plugin parametrizes ``pbs_cell`` last, so its part of an item id is always the id's last
``-``-separated part, one word whatever the user's own ids are:

- ``r2c3``: the cell in row 2, column 3;
- ``r2c3_control``: the same cell in the control arm of ``--pbs-control``;
- ``s2_r2c3``: stage 2 of ``--pbs-early-stop`` in that cell.

Everything before it is the user's: ``test_x[s2-r0c0]`` is cell r0c0 of variant ``s2`` of a
test without early stop, never stage 2 of ``test_x``. :class:`CellParam` builds the part,
:func:`parse_item_id` reads a node id back; nothing else in the package spells the grammar.
The *test key*, the node id without the plugin's part, names a pbs test in reports, journals
and the early-stop board.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import pytest

__all__ = [
    "CellItem",
    "CellParam",
    "cell_items",
    "cell_param",
    "cell_params",
    "definition_of",
    "early_stop_cells",
    "order_stages",
    "parse_item_id",
    "stem_clash",
    "test_key",
]

ARMS = ("distractor", "control")
_CELL = re.compile(
    r"(?:s(?P<stage>[1-9][0-9]*)_)?r(?P<row>[0-9]+)c(?P<col>[0-9]+)(?P<control>_control)?"
)


@dataclass(frozen=True)
class CellParam:
    """What one cell item is parametrized with: its cell, arm and early-stop stage.

    Attributes
    ----------
    row, col : int
        The grid cell.
    arm : str
        ``"distractor"``, or ``"control"`` for the control arm of ``--pbs-control``.
    stage : int
        Stage of ``--pbs-early-stop`` (1-based; 0: the test has no early stop).
    """

    row: int
    col: int
    arm: str = "distractor"
    stage: int = 0

    @property
    def id(self) -> str:
        """The plugin's part of the item id: ``r2c3``, ``r2c3_control`` or ``s2_r2c3``."""
        stage = f"s{self.stage}_" if self.stage else ""
        control = "_control" if self.arm == "control" else ""
        return f"{stage}r{self.row}c{self.col}{control}"


@dataclass(frozen=True)
class CellItem:
    """A cell item's node id, read back: the pbs test it belongs to and its parameter."""

    key: str
    param: CellParam


def parse_item_id(nodeid: str) -> CellItem | None:
    """``CellItem`` of a cell item's node id, or None when the id names no cell item."""
    definition, bracket, params = nodeid.partition("[")
    if not bracket or not params.endswith("]"):
        return None
    rest, _, own = params[:-1].rpartition("-")
    found = _CELL.fullmatch(own)
    if found is None:
        return None
    param = CellParam(
        int(found["row"]),
        int(found["col"]),
        "control" if found["control"] else "distractor",
        int(found["stage"] or 0),
    )
    return CellItem(f"{definition}[{rest}]" if rest else definition, param)


def definition_of(item: pytest.Item) -> str:
    """The node id of an item's test function, without any parameters (``mod.py::test_x``)."""
    return item.nodeid.partition("[")[0]


def cell_param(item: pytest.Item) -> CellParam | None:
    """The :class:`CellParam` an item was parametrized with (None: not a cell item)."""
    callspec = getattr(item, "callspec", None)
    param = callspec.params.get("pbs_cell") if callspec is not None else None
    return param if isinstance(param, CellParam) else None


def test_key(item: pytest.Item) -> str:
    """The pbs test an item belongs to: its node id without the plugin's part."""
    parsed = parse_item_id(item.nodeid) if cell_param(item) is not None else None
    return parsed.key if parsed is not None else item.nodeid


def cell_params(grid: int, *, arms: Sequence[str] = ARMS[:1], stages: int = 0) -> list[CellParam]:
    """Every cell item of a test, in run order: arm-major, or stage-major with early stop
    (every cell gets its first rollouts before any cell gets more)."""
    cells = [(r, c) for r in range(grid) for c in range(grid)]
    if stages:
        return [CellParam(r, c, "distractor", s) for s in range(1, stages + 1) for r, c in cells]
    return [CellParam(r, c, arm) for arm in arms for r, c in cells]


def cell_items(nodeids: Iterable[str]) -> int:
    """How many of ``nodeids`` are cell items."""
    return sum(parse_item_id(nodeid) is not None for nodeid in nodeids)


def early_stop_cells(nodeids: Iterable[str]) -> dict[str, dict[int, set[tuple[int, int]]]]:
    """``test key -> {stage: cells}`` of the early-stop items among ``nodeids``."""
    found: dict[str, dict[int, set[tuple[int, int]]]] = {}
    for nodeid in nodeids:
        item = parse_item_id(nodeid)
        if item is not None and item.param.stage:
            cells = found.setdefault(item.key, {}).setdefault(item.param.stage, set())
            cells.add((item.param.row, item.param.col))
    return found


def order_stages(items: list[pytest.Item]) -> None:
    """Put early-stop items back into stage-major order, in place.

    A stage-``j`` item waits for the decision on stage ``j - 1``: run before the items of that
    stage (as a plugin that shuffles the items would have it) it would wait for items queued
    behind it. The early-stop items keep the places they hold among the others and their
    order within a stage; only an item of a later stage never precedes one of an earlier
    stage. Every process sorts the same collection the same way, so xdist's workers agree.
    """
    places = [i for i, item in enumerate(items) if _stage(item)]
    staged = sorted((items[i] for i in places), key=_stage)
    for place, item in zip(places, staged, strict=True):
        items[place] = item


def _stage(item: pytest.Item) -> int:
    param = cell_param(item)
    return param.stage if param is not None else 0


def stem_clash(keys: Iterable[str], seen: dict[str, str], stem: Callable[[str], str]) -> str | None:
    """The first of ``keys`` whose report stem another test key in ``seen`` already has.

    ``seen`` maps stems to the test keys that have them and is updated; ``stem`` is the
    stem rule (``report_stem``). Returns the error message, or None.
    """
    for key in keys:
        name = stem(key)
        other = seen.setdefault(name, key)
        if other != key:
            return (
                f"pbs tests {other} and {key} would share the report files, journal and stage "
                f"plan {name}.*: their ids differ only in characters a file name cannot hold "
                "(or in the folder of their module); rename one of the tests, modules or "
                "factor levels, or give parametrize ids that tell them apart "
                "(pytest.param(..., id=...))"
            )
    return None
