"""The JSON documents' shapes as TypedDicts, key for key as ``pytest_pbs/schemas/`` names them.

The report (``report.schema.json``, ``<stem>.report.json``): the map fields of one run
(:class:`MapFieldsJson`), its cells and regions on the search grid, and the mixed-resolution
fields of a refining search (:class:`LeafFieldsJson`); the whole document, with the fields a
run adds beside its map (:class:`ReportMetaJson`), is :class:`ReportJson`. The demo-collection
manifest (``manifest.schema.json``): one position to collect (:class:`ManifestPositionJson`).
Keys a schema does not require are ``NotRequired``; where a schema allows further keys, these
types leave them out.
"""

from __future__ import annotations

from typing import NotRequired, TypedDict

__all__ = [
    "CellJson",
    "ControlJson",
    "LeafFieldsJson",
    "LeafJson",
    "LeafRegionJson",
    "ManifestPositionJson",
    "MapFieldsJson",
    "RegionJson",
    "ReportJson",
    "ReportMetaJson",
    "ResolutionJson",
    "TopViewFileJson",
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


class ControlJson(TypedDict):
    """``control``: the control arm's rollouts (distractor removed), overall and per cell."""

    n_rollouts: int
    failures: int
    n_errors: int
    fr: float | None
    cells_n: list[list[int]]
    cells_failures: list[list[int]]
    #: each error outcome's cell, ``k``, seed, position and message
    errors: list[dict[str, object]]


class TopViewFileJson(TypedDict):
    """``top_view``: the scene's top view written beside the report, and the world rectangle
    it covers."""

    file: str
    extent: list[float]


class ReportMetaJson(TypedDict, total=False):
    """The fields beside the map that the plugin and ``analyze`` give a report: where it came
    from, the test's settings and labels, the cells it lacks, its control arm."""

    test: str | None
    source: str
    reproduce: str | None
    settings: dict[str, object]
    scene: str | None
    policy: str | None
    instruction: str | None
    missing_cells: list[list[int]]
    empty_cells: list[list[int]]
    levels: dict[str, str | int | float | bool]
    control: ControlJson


class ReportJson(MapFieldsJson, ReportMetaJson):
    """A whole report (``<stem>.report.json``): its map fields, its meta fields, and the
    sections a run adds (each an object whose keys the schema names; read with ``.get``)."""

    version: NotRequired[int]
    morans_p: NotRequired[float | None]
    morans_p_clustering: NotRequired[float | None]
    seed: NotRequired[int | None]
    note: NotRequired[str | None]
    scan: NotRequired[dict[str, object] | None]
    power: NotRequired[dict[str, object] | None]
    verdict: NotRequired[dict[str, object]]
    early_stop: NotRequired[dict[str, object]]
    baseline: NotRequired[dict[str, object]]
    stage_note: NotRequired[str]
    timings: NotRequired[dict[str, object]]
    top_view: NotRequired[TopViewFileJson]
    resolution: NotRequired[ResolutionJson]
    leaves: NotRequired[list[LeafJson]]
    leaf_regions: NotRequired[list[LeafRegionJson]]
    strategies: NotRequired[list[dict[str, object]]]
    paired_differences: NotRequired[dict[str, object]]
    #: set by the session where ``--pbs-baseline`` has no entry for the test
    not_gated: NotRequired[str]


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
