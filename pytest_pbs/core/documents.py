"""The JSON documents' shapes as TypedDicts, key for key as ``pytest_pbs/schemas/`` names them.

The report (``report.schema.json``, ``<stem>.report.json``): the map fields of one run
(:class:`MapFieldsJson`), its cells and regions on the search grid, and the mixed-resolution
fields of a refining search (:class:`LeafFieldsJson`). The demo-collection manifest
(``manifest.schema.json``): one position to collect (:class:`ManifestPositionJson`). Keys a
schema does not require are ``NotRequired``; where a schema allows further keys, these types
leave them out.
"""

from __future__ import annotations

from typing import NotRequired, TypedDict

__all__ = [
    "CellJson",
    "LeafFieldsJson",
    "LeafJson",
    "LeafRegionJson",
    "ManifestPositionJson",
    "MapFieldsJson",
    "RegionJson",
    "ResolutionJson",
]


class CellJson(TypedDict):
    """One search-grid cell (``cells[i]``)."""

    row: int
    col: int
    bounds: NotRequired[list[float]]
    n: int
    failures: int
    n_errors: NotRequired[int]
    fr: float | None
    wilson: NotRequired[list[float] | None]
    llr: float
    selected: bool
    region: int | None
    feasible: NotRequired[bool]
    #: ``[[seed, failed], ...]`` of the cell's rollouts (plugin reports; an extra key there)
    outcomes: NotRequired[list[list[int]]]


class _BlindSpotJson(TypedDict):
    """What a region and a leaf region both say of their blind spot."""

    id: int
    bounds: list[float]
    llr: float
    p_in: float
    p_out: float
    n_in: NotRequired[int]
    failures_in: NotRequired[int]


class RegionJson(_BlindSpotJson):
    """One blind spot on the search grid (``regions[i]``): edge-connected selected cells."""

    cells: list[list[int]]


class MapFieldsJson(TypedDict):
    """The map fields every report has (the schema's required keys, with ``failures`` and
    ``n_errors``)."""

    grid: int
    workspace: list[float]
    n_rollouts: int
    failures: NotRequired[int]
    n_errors: NotRequired[int]
    fr: float | None
    morans_i: float | None
    region_llr: float
    scan_p: float | None
    max_window: int | None
    selection: str
    cells: list[CellJson]
    regions: list[RegionJson]


class ResolutionJson(TypedDict):
    """``resolution``: leaves down to ``depth``, the finest grid's side, the deepest level."""

    depth: int
    finest_grid: int
    max_level: int


class LeafJson(TypedDict):
    """One leaf of a refining search (``leaves[i]``), row and col in its level's grid."""

    level: int
    row: int
    col: int
    bounds: list[float]
    n: int
    failures: int
    fr: float | None
    selected: bool
    region: int | None


class LeafRegionJson(_BlindSpotJson):
    """One blind spot at mixed resolution (``leaf_regions[i]``), leaves as
    ``[level, row, col]``."""

    leaves: list[list[int]]


class LeafFieldsJson(TypedDict):
    """The mixed-resolution fields a refining search adds to its report."""

    resolution: ResolutionJson
    leaves: list[LeafJson]
    leaf_regions: list[LeafRegionJson]


class ManifestPositionJson(TypedDict):
    """One demonstration position of a manifest (``positions[i]``)."""

    id: int
    x: float
    y: float
    seed: int
    cell: list[int]
    region: NotRequired[int]
    k: NotRequired[int]
    collected: bool
