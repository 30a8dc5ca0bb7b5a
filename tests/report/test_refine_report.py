"""Mixed-resolution reports: ``simulate --strategy refine`` output, its figures and manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pytest_pbs.cli import main
from pytest_pbs.core.files import read_json_document
from pytest_pbs.report import heatmaps
from pytest_pbs.report.manifest import (
    build_manifest,
    read_manifest,
    write_manifest,
    write_placement_guide,
)


@pytest.fixture
def refined_report(tmp_path: Path) -> dict[str, Any]:
    """A refine report from ``pytest-pbs simulate`` on a synthetic truth map (a test double)."""
    truth = np.full((14, 14), 0.1)
    truth[5:10, 3:8] = 0.8
    path = tmp_path / "synthetic_truth.npy"
    np.save(path, truth)
    out = tmp_path / "sim.json"
    code = main(
        [
            "simulate", "--truth", str(path), "--workspace=0,1,0,1", "--grid", "7",
            "--budget", "980", "--strategy", "refine", "--repeats", "2", "--seed", "0",
            "--permutations", "99", "--json", str(out), "--quiet",
        ]
    )  # fmt: skip
    assert code == 0
    report: dict[str, Any] = read_json_document(out, "report")
    return report


def test_simulate_writes_leaves_below_the_grid(refined_report: dict[str, Any]) -> None:
    report = refined_report
    assert report["resolution"] == {"depth": 1, "finest_grid": 14, "max_level": 1}
    assert sum(leaf["n"] for leaf in report["leaves"]) == report["n_rollouts"] == 980
    assert len(report["leaf_regions"]) == 1
    region = report["leaf_regions"][0]
    # the region's box is the plateau's (fine rows 5..9, cols 3..7), not a 7 x 7 cell union
    assert region["bounds"] == pytest.approx([3 / 14, 8 / 14, 5 / 14, 10 / 14])
    assert report["cells"] and report["regions"] is not None  # the level-0 view stays


def test_figures_draw_the_leaves(refined_report: dict[str, Any]) -> None:
    flat = {key: value for key, value in refined_report.items() if key not in ("leaves",)}
    refined = heatmaps.failure_rate_heatmap(refined_report)
    plain = heatmaps.failure_rate_heatmap(flat)
    assert refined.png.startswith(b"\x89PNG") and refined.png != plain.png
    assert heatmaps.top_view_figure(refined_report).png.startswith(b"\x89PNG")


def test_manifest_positions_lie_in_the_selected_leaves(
    refined_report: dict[str, Any], tmp_path: Path
) -> None:
    manifest = build_manifest(
        refined_report, scene_name="double", instruction="x", policy="p", feasible=None, n_demos=30
    )
    assert manifest["n_demos"] == 30
    assert manifest["regions"][0]["leaves"]
    boxes = [leaf["bounds"] for leaf in refined_report["leaves"] if leaf["selected"]]
    for position in manifest["positions"]:
        x, y = position["x"], position["y"]
        assert any(x0 <= x < x1 and y0 <= y < y1 for x0, x1, y0, y1 in boxes), position
    assert read_manifest(write_manifest(manifest, tmp_path / "m.manifest.json")) is not None
    guide = write_placement_guide(manifest, None, tmp_path / "m.placement.png")
    assert guide.read_bytes().startswith(b"\x89PNG")


@pytest.mark.slow
def test_html_lists_the_regions_below_the_grid(refined_report: dict[str, Any]) -> None:
    from pytest_pbs.report.html import render_html_report

    page = render_html_report(refined_report)
    assert 'id="leaf-regions"' in page and "L1:r" in page
    flat = {k: v for k, v in refined_report.items() if k not in ("leaves", "leaf_regions")}
    assert "leaf-regions" not in render_html_report(flat)
