"""The demo-collection manifest (``docs/method.md``, mitigation) and its printable placement guide.

:func:`build_manifest` turns a report's selected regions into ``N_demo`` feasible distractor
positions, drawn with the core's seeded sampler (:func:`pytest_pbs.core.seeding.sample_position`)
inside the region cells, on a sub-run of their own (:data:`DEMO_SUB_RUN`) so that they differ from
the test's positions yet are reproducible from ``(seed, row, col, k)``. Demos are split evenly
over the region cells (the first cells in canonical order take the remainder); a cell with no
feasible point gets none and its share goes to the others.

The manifest is pure data (no simulator, no matplotlib); :func:`write_placement_guide` draws the
table's top view with the numbered positions, for a person placing the distractor by hand.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NotRequired, TypedDict

from pytest_pbs.core.defaults import DEFAULT_DEMOS
from pytest_pbs.core.documents import ManifestPositionJson, ReportJson
from pytest_pbs.core.files import VERSIONS, read_json_document, write_json_document
from pytest_pbs.core.seeding import Position, sample_position
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError

# the printable guide lives in its own module; callers import it from here as before
from pytest_pbs.report.placement_guide import write_placement_guide

__all__ = [
    "DEMO_SUB_RUN",
    "MANIFEST_VERSION",
    "ManifestCellJson",
    "ManifestRegionJson",
    "build_manifest",
    "demo_draws",
    "mark_collected",
    "portable_policy",
    "read_manifest",
    "write_manifest",
    "write_placement_guide",
]


#: ``sub_run`` of :func:`sample_position` reserved for demo positions ("DEMO" in ASCII).
DEMO_SUB_RUN = 0x44454D4F
#: Extra draw indices a cell may use when a draw finds no feasible point.
_SPARE_DRAWS = 20
MANIFEST_VERSION = VERSIONS["manifest"]


class ManifestCellJson(TypedDict):
    """One region cell of a manifest (``cells[i]``): its demo quota and how many are done."""

    row: int
    col: int
    region: int
    bounds: NotRequired[list[float]]
    quota: int
    collected: int
    missing: int
    #: world bounds of the region's leaves in this cell (a mixed-resolution report)
    leaf_bounds: NotRequired[list[list[float]]]


class ManifestRegionJson(TypedDict):
    """One region of a manifest (``regions[i]``), as the report selected it."""

    id: int
    cells: list[list[int]]
    bounds: list[float]
    llr: NotRequired[float | None]
    p_in: NotRequired[float | None]
    p_out: NotRequired[float | None]
    #: ``[level, row, col]`` of the region's leaves (a mixed-resolution report)
    leaves: NotRequired[list[list[int]]]


def _leaf_regions(report: ReportJson) -> list[dict[str, Any]] | None:
    """A mixed-resolution report's regions with the coarse ``cells`` they touch, else None.

    Each region keeps its ``leaves`` (``[[level, row, col], ...]``); its ``cells`` are the
    search-grid cells those leaves lie in, so positions are drawn cell by cell as before and
    kept only inside the region's leaves.
    """
    if not report.get("leaves") or not any(int(e["level"]) > 0 for e in report["leaves"]):
        return None
    regions = []
    for region in report.get("leaf_regions") or []:
        leaves = [(int(a), int(b), int(c)) for a, b, c in region["leaves"]]
        cells = sorted({(row >> level, col >> level) for level, row, col in leaves})
        regions.append({**region, "cells": [list(c) for c in cells], "leaves": leaves})
    return regions


def _leaf_boxes(
    regions: Sequence[Mapping[str, Any]], grid: Grid
) -> dict[tuple[int, int], list[tuple[float, float, float, float]]]:
    """World bounds of the selected leaves, by the search-grid cell they lie in."""
    boxes: dict[tuple[int, int], list[tuple[float, float, float, float]]] = {}
    for region in regions:
        for level, row, col in region["leaves"]:
            bounds = Grid(grid.workspace, grid.n << level).cell_bounds(row, col)
            boxes.setdefault((row >> level, col >> level), []).append(bounds)
    return boxes


def _inside(x: float, y: float, boxes: Sequence[tuple[float, float, float, float]]) -> bool:
    return any(x0 <= x < x1 and y0 <= y < y1 for x0, x1, y0, y1 in boxes)


def _region_cells(report: ReportJson) -> list[tuple[int, int, int]]:
    """``(region id, row, col)`` of every region cell, in canonical order, each cell once."""
    seen: set[tuple[int, int]] = set()
    cells: list[tuple[int, int, int]] = []
    leaf_regions = _leaf_regions(report)
    regions: Sequence[Mapping[str, Any]] = (
        leaf_regions if leaf_regions is not None else list(report.get("regions") or [])
    )
    for region in sorted(regions, key=lambda r: int(r["id"])):
        for row, col in sorted((int(r), int(c)) for r, c in region["cells"]):
            if (row, col) not in seen:
                seen.add((row, col))
                cells.append((int(region["id"]), row, col))
    return cells


def build_manifest(
    report: ReportJson,
    *,
    scene_name: str | None,
    instruction: str | None,
    policy: str | None,
    feasible: Callable[[float, float], bool] | None,
    n_demos: int = DEFAULT_DEMOS,
    seed: int | None = None,
    draws: Mapping[tuple[int, int], Sequence[Position | None]] | None = None,
) -> dict[str, object]:
    """The demo-collection manifest of a report's selected regions.

    Parameters
    ----------
    report
        A report dict (``schemas/report.schema.json``) with ``grid``, ``workspace`` and ``regions``.
    scene_name
        The scene's registry name (``"tabletop"``), recorded for the collector.
    instruction
        The task instruction.
    policy
        The policy checkpoint (path or hub id) the report is about.
    feasible
        The scene's feasibility test ``(x, y) -> bool``; ``None`` accepts every point.
    n_demos
        Number of demonstrations to collect over all regions (``>= 0``).
    seed
        Seed of the draws; default the report's run seed (0 if it has none).
    draws
        The cells' demo draws already checked for feasibility where the test ran (see
        :func:`demo_draws`); when given, ``feasible`` is not called and a cell without draws
        counts as infeasible.

    Returns
    -------
    dict
        JSON-serialisable: ``scene``, ``instruction``, ``policy``, ``seed``, ``n_demos``,
        ``workspace``, ``grid``, ``regions`` (id, cells, world bounds, LLR, p_in, p_out),
        ``cells`` (row, col, region, bounds, ``quota``, ``collected``, ``missing``),
        ``positions`` (``id`` from 1, ``x``, ``y``, ``seed``, ``cell``, ``region``, ``k``,
        ``collected``), ``infeasible_cells`` and ``missing`` (demos still to collect).

    Raises
    ------
    PbsInputError
        If ``n_demos`` is negative or not an integer.
    """
    if isinstance(n_demos, bool) or not isinstance(n_demos, int) or n_demos < 0:
        raise PbsInputError(f"number of demos must be an integer >= 0, got {n_demos!r}")
    grid = Grid(
        Workspace.from_sequence(report["workspace"], where="report workspace"), int(report["grid"])
    )
    run_seed = int(seed if seed is not None else (report.get("seed") or 0))
    labels = {"scene": scene_name, "instruction": instruction, "policy": policy}
    return _manifest(report, labels, _Draws(grid, run_seed, feasible, draws), n_demos)


def _manifest(
    report: ReportJson, labels: Mapping[str, str | None], draw: _Draws, n_demos: int
) -> dict[str, object]:
    """:func:`build_manifest` once its arguments are checked."""
    leaf_regions = _leaf_regions(report)
    boxes = _leaf_boxes(leaf_regions, draw.grid) if leaf_regions is not None else {}
    usable, infeasible = _usable_cells(_region_cells(report), draw)
    positions, cells = _draw_demos(draw, usable, _quotas(usable, n_demos), boxes)
    regions = _manifest_regions(report, leaf_regions)
    manifest: dict[str, object] = {
        "kind": "pytest-pbs demo-collection manifest",
        "version": MANIFEST_VERSION,
        **labels,
        "test": report.get("test"),
        "seed": draw.run_seed,
        "sub_run": DEMO_SUB_RUN,
        "n_demos": len(positions),
        "n_demos_requested": n_demos,
        "workspace": list(draw.grid.workspace.as_tuple()),
        "grid": draw.grid.n,
        "regions": regions,
        "cells": cells,
        "positions": positions,
        "infeasible_cells": infeasible,
        "missing": len(positions),
    }
    if not regions:
        manifest["note"] = "the report selected no region: no demonstrations are needed"
    return manifest


@dataclass(frozen=True)
class _Draws:
    """Where one manifest's demo draws come from: ``at(row, col, k)`` is draw ``k`` of a cell."""

    grid: Grid
    run_seed: int
    feasible: Callable[[float, float], bool] | None
    draws: Mapping[tuple[int, int], Sequence[Position | None]] | None

    def at(self, row: int, col: int, k: int) -> Position | None:
        return _draw(self.grid, row, col, k, self.run_seed, self.feasible, self.draws)


def _usable_cells(
    candidates: Sequence[tuple[int, int, int]], draw: _Draws
) -> tuple[list[tuple[int, int, int]], list[list[int]]]:
    """The region cells whose first draw is feasible, and ``[row, col]`` of the others.

    A cell whose first draws find no feasible point is left out and its share moves on.
    """
    usable = [c for c in candidates if draw.at(c[1], c[2], 0) is not None]
    infeasible = [[row, col] for region, row, col in candidates if (region, row, col) not in usable]
    return usable, infeasible


def _quotas(usable: Sequence[tuple[int, int, int]], n_demos: int) -> dict[tuple[int, int], int]:
    """Demos per usable cell: split evenly, the first cells in canonical order take the rest."""
    quotas = {(row, col): 0 for _, row, col in usable}
    for index in range(n_demos if usable else 0):
        _, row, col = usable[index % len(usable)]
        quotas[(row, col)] += 1
    return quotas


def _draw_demos(
    draw: _Draws,
    usable: Sequence[tuple[int, int, int]],
    quotas: Mapping[tuple[int, int], int],
    boxes: Mapping[tuple[int, int], list[tuple[float, float, float, float]]],
) -> tuple[list[ManifestPositionJson], list[ManifestCellJson]]:
    """The manifest's ``positions`` (numbered from 1) and ``cells``, cell by cell."""
    positions: list[ManifestPositionJson] = []
    cells: list[ManifestCellJson] = []
    for region, row, col in usable:
        found = _cell_demos(draw, (region, row, col), quotas[(row, col)], boxes.get((row, col)))
        for position in found:
            position["id"] = len(positions) + 1
            positions.append(position)
        entry: ManifestCellJson = {
            "row": row,
            "col": col,
            "region": region,
            "bounds": list(draw.grid.cell_bounds(row, col)),
            "quota": len(found),
            "collected": 0,
            "missing": len(found),
        }
        if (row, col) in boxes:
            entry["leaf_bounds"] = [list(b) for b in boxes[(row, col)]]
        cells.append(entry)
    return positions, cells


def _cell_demos(
    draw: _Draws,
    cell: tuple[int, int, int],
    quota: int,
    leaf_boxes: Sequence[tuple[float, float, float, float]] | None,
) -> list[ManifestPositionJson]:
    """Up to ``quota`` demo positions of ``(region, row, col)``, inside its leaves if given."""
    region, row, col = cell
    found: list[ManifestPositionJson] = []
    limit = quota + _SPARE_DRAWS if leaf_boxes is None else 4 * quota + _SPARE_DRAWS
    k = 0
    while len(found) < quota and k < limit:
        position = draw.at(row, col, k)
        if position is not None and (
            leaf_boxes is None or _inside(position.x, position.y, leaf_boxes)
        ):
            found.append(
                {
                    "id": 0,  # numbered over the whole manifest by the caller
                    "x": position.x,
                    "y": position.y,
                    "seed": position.seed,
                    "cell": [row, col],
                    "region": region,
                    "k": k,
                    "collected": False,
                }
            )
        k += 1
    return found


def _manifest_regions(
    report: ReportJson, leaf_regions: list[dict[str, Any]] | None
) -> list[ManifestRegionJson]:
    """The manifest's ``regions``: the report's (or, mixed-resolution, its leaf regions)."""
    regions: list[ManifestRegionJson] = [
        {
            "id": int(r["id"]),
            "cells": [[int(a), int(b)] for a, b in r["cells"]],
            "bounds": [float(v) for v in r["bounds"]],
            "llr": r.get("llr"),
            "p_in": r.get("p_in"),
            "p_out": r.get("p_out"),
        }
        for r in (leaf_regions if leaf_regions is not None else report.get("regions") or [])
    ]
    if leaf_regions is not None:
        for entry, r in zip(regions, leaf_regions, strict=True):
            entry["leaves"] = [list(leaf) for leaf in r["leaves"]]
    return regions


def _draw(
    grid: Grid,
    row: int,
    col: int,
    k: int,
    run_seed: int,
    feasible: Callable[[float, float], bool] | None,
    draws: Mapping[tuple[int, int], Sequence[Position | None]] | None = None,
) -> Position | None:
    if draws is not None:
        cell = draws.get((row, col), ())
        return cell[k] if k < len(cell) else None
    return sample_position(grid, row, col, k, run_seed, feasible, sub_run=DEMO_SUB_RUN)


def demo_draws(
    grid: Grid,
    row: int,
    col: int,
    run_seed: int,
    feasible: Callable[[float, float], bool] | None,
    n_demos: int = DEFAULT_DEMOS,
) -> list[Position | None]:
    """Every demo draw :func:`build_manifest` may use in cell ``(row, col)``.

    The worker that ran the cell computes them with the test's own feasibility, so the
    controller builds the manifest without the scene. A cell whose first draw is infeasible
    is left out of a manifest, so only that draw is returned then.

    Parameters
    ----------
    grid, row, col
        The cell.
    run_seed
        The test's run seed.
    feasible
        The test's feasibility ``(x, y) -> bool`` (``None`` accepts every point).
    n_demos
        The most demos a manifest asks for (one cell may get all of them).
    """
    first = _draw(grid, row, col, 0, run_seed, feasible)
    if first is None:
        return [None]
    return [first] + [
        _draw(grid, row, col, k, run_seed, feasible) for k in range(1, n_demos + _SPARE_DRAWS)
    ]


def mark_collected(manifest: Mapping[str, Any], position_ids: Collection[int]) -> dict[str, object]:
    """A copy of ``manifest`` with positions ``position_ids`` collected and the counts updated.

    Parameters
    ----------
    manifest
        A manifest from :func:`build_manifest` (or read back from its JSON).
    position_ids
        ``id`` of every position whose successful demo is now stored (earlier ones are kept).
    """
    done = set(position_ids)
    # the manifest's lists as build_manifest wrote them (read_manifest checked the schema)
    stored: list[ManifestPositionJson] = manifest["positions"]
    stored_cells: list[ManifestCellJson] = manifest["cells"]
    positions: list[ManifestPositionJson] = [
        {**p, "collected": bool(p.get("collected")) or int(p["id"]) in done} for p in stored
    ]
    per_cell: dict[tuple[int, int], int] = {}
    for p in positions:
        if p["collected"]:
            key = (int(p["cell"][0]), int(p["cell"][1]))
            per_cell[key] = per_cell.get(key, 0) + 1
    cells: list[ManifestCellJson] = []
    for cell in stored_cells:
        collected = per_cell.get((int(cell["row"]), int(cell["col"])), 0)
        cells.append(
            {**cell, "collected": collected, "missing": max(int(cell["quota"]) - collected, 0)}
        )
    return {
        **manifest,
        "positions": positions,
        "cells": cells,
        "missing": sum(c["missing"] for c in cells),
    }


def portable_policy(policy: str | None, folder: str | Path) -> str | None:
    """``policy`` as a manifest in ``folder`` stores it: an absolute local path relative to it.

    A checkpoint folder given as an absolute path (``/home/me/repo/ckpt``) becomes relative to
    the folder the manifest is written to (``../ckpt``), so that the manifest names no machine
    path and still finds the checkpoint from its own place; a relative path, a hub id or a
    ``ws://`` address is kept as given. Paths on another drive (no relative form) are kept too.
    """
    if not policy or not os.path.isabs(policy) or not os.path.exists(policy):
        return policy
    try:
        return os.path.relpath(policy, Path(folder).resolve())
    except ValueError:
        return policy


def write_manifest(manifest: Mapping[str, Any], path: str | Path) -> Path:
    """Write a manifest as indented JSON (``<stem>.manifest.json``), atomically.

    The ``policy`` entry is stored by :func:`portable_policy` (relative to the manifest's
    folder when it is an absolute local path).
    """
    folder = Path(path).parent
    return write_json_document(
        path, {**manifest, "policy": portable_policy(manifest.get("policy"), folder)}
    )


def read_manifest(path: str | Path) -> dict[str, Any]:
    """Read and validate a manifest JSON (``schemas/manifest.schema.json``).

    Raises
    ------
    PbsInputError
        If the file is missing, not JSON or breaks the manifest schema; the message names the
        file and the field.
    """
    return read_json_document(path, "manifest")
