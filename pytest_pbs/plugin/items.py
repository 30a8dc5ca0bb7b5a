"""The items of a pbs test (one per grid cell) and the one grammar of their ids.

The plugin parametrizes ``pbs_cell`` last, so its part of an item id always ends the id:

- ``r2c3``: the cell in row 2, column 3;
- ``r2c3_control``: the same cell in the control arm of ``--pbs-control``;
- ``s2-r2c3``: stage 2 of ``--pbs-early-stop`` in that cell.

Everything before it is the user's. :class:`CellParam` builds the part, :func:`parse_item_id`
reads a node id back; nothing else in the package spells the grammar. The *test key*, the node id
without the plugin's part, names a pbs test in reports, journals and the early-stop board.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import pytest

__all__ = [
    "CellItem",
    "CellParam",
    "cell_items",
    "cell_param",
    "cell_params",
    "definition_of",
    "parse_item_id",
    "test_key",
]

ARMS = ("distractor", "control")
_CELL = re.compile(
    r"(?:^|-)(?:s(?P<stage>[0-9]+)-)?r(?P<row>[0-9]+)c(?P<col>[0-9]+)(?P<control>_control)?$"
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
        """The plugin's part of the item id: ``r2c3``, ``r2c3_control`` or ``s2-r2c3``."""
        stage = f"s{self.stage}-" if self.stage else ""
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
    params = params[:-1]
    found = _CELL.search(params)
    if found is None:
        return None
    rest = params[: found.start()]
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
    definition = definition_of(item)
    param = cell_param(item)
    callspec = getattr(item, "callspec", None)
    full = callspec.id if callspec is not None else ""
    # strip only the plugin's own (last) part: a user's id may look like "r0c0" too
    own = param.id if param is not None else ""
    rest = full[: -len(own)].removesuffix("-") if own and full.endswith(own) else full
    return f"{definition}[{rest}]" if rest else definition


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
