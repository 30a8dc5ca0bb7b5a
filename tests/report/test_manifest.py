"""Demo-collection manifest: positions inside the regions, feasible, reproducible; the guide."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.report.manifest import (
    DEFAULT_DEMOS,
    build_manifest,
    mark_collected,
    read_manifest,
    write_manifest,
    write_placement_guide,
)


def _feasible(x: float, y: float) -> bool:
    """A scene double: a round fixture at (0.05, -0.05) of radius 4 cm is off limits."""
    return (x - 0.05) ** 2 + (y + 0.05) ** 2 > 0.04**2


def _build(report: dict, **kwargs: Any) -> dict:
    options: dict[str, Any] = {
        "scene_name": "double",
        "instruction": "put the red cube in the bowl",
        "policy": "ckpt/synthetic",
        "feasible": _feasible,
    }
    options.update(kwargs)
    return build_manifest(report, **options)


def test_positions_lie_inside_the_regions_and_are_feasible(synthetic: tuple) -> None:
    _, _, report = synthetic
    assert report["regions"], "the synthetic run must select a region"
    manifest = _build(report)
    grid = Grid(Workspace(*report["workspace"]), report["grid"])
    region_cells = {tuple(c) for r in report["regions"] for c in r["cells"]}
    assert manifest["n_demos"] == DEFAULT_DEMOS == len(manifest["positions"])
    for position in manifest["positions"]:
        cell = tuple(position["cell"])
        assert cell in region_cells
        assert grid.cell_of(position["x"], position["y"]) == cell
        x0, x1, y0, y1 = next(r for r in report["regions"] if r["id"] == position["region"])[
            "bounds"
        ]
        assert x0 <= position["x"] <= x1 and y0 <= position["y"] <= y1
        assert _feasible(position["x"], position["y"])
        assert isinstance(position["seed"], int)
    assert [p["id"] for p in manifest["positions"]] == list(range(1, DEFAULT_DEMOS + 1))
    quotas = [c["quota"] for c in manifest["cells"]]
    assert sum(quotas) == DEFAULT_DEMOS and max(quotas) - min(quotas) <= 1
    assert manifest["missing"] == DEFAULT_DEMOS
    assert all(c["missing"] == c["quota"] for c in manifest["cells"])
    for key in ("scene", "instruction", "policy", "regions", "workspace", "seed"):
        assert manifest[key] is not None
    json.dumps(manifest, allow_nan=False)


def test_same_seed_same_positions_other_seed_other_positions(synthetic: tuple) -> None:
    _, _, report = synthetic
    first = _build(report, n_demos=10, seed=4)
    assert first == _build(report, n_demos=10, seed=4)
    other = _build(report, n_demos=10, seed=5)
    assert [p["x"] for p in first["positions"]] != [p["x"] for p in other["positions"]]


def test_infeasible_cell_passes_its_share_on(synthetic: tuple) -> None:
    _, _, report = synthetic
    blocked = tuple(report["regions"][0]["cells"][0])
    grid = Grid(Workspace(*report["workspace"]), report["grid"])

    def feasible(x: float, y: float) -> bool:
        return grid.cell_of(x, y) != blocked

    manifest = _build(report, feasible=feasible, n_demos=9)
    assert manifest["infeasible_cells"] == [list(blocked)]
    assert len(manifest["positions"]) == 9
    assert all(tuple(p["cell"]) != blocked for p in manifest["positions"])


def test_no_region_no_demos(synthetic: tuple) -> None:
    _, _, report = synthetic
    manifest = _build({**report, "regions": []})
    assert manifest["positions"] == [] and manifest["missing"] == 0 and "note" in manifest


def test_bad_demo_count() -> None:
    with pytest.raises(PbsInputError, match="demos"):
        build_manifest(
            {"grid": 2, "workspace": [0, 1, 0, 1], "regions": []},
            scene_name=None,
            instruction=None,
            policy=None,
            feasible=None,
            n_demos=-1,
        )


def test_mark_collected_counts_down(synthetic: tuple, tmp_path: Path, assert_schema_valid) -> None:
    _, _, report = synthetic
    manifest = _build(report, n_demos=8)
    done = mark_collected(manifest, [1, 2, 3])
    assert done["missing"] == 5
    assert sum(c["collected"] for c in done["cells"]) == 3
    path = write_manifest(done, tmp_path / "x.manifest.json")
    assert_schema_valid(path)
    assert read_manifest(path) == done


def test_placement_guide_is_a_png(synthetic: tuple, tmp_path: Path) -> None:
    _, _, report = synthetic
    path = write_placement_guide(_build(report), None, tmp_path / "x.placement.png")
    assert path.read_bytes().startswith(b"\x89PNG")
