"""Heatmap figures: valid PNGs, one hover area per cell, the fixed colour conventions."""

from __future__ import annotations

import sys
from typing import Any

import pytest

from pytest_pbs.core.records import read_rollout_log
from pytest_pbs.errors import PbsMissingExtraError
from pytest_pbs.report import heatmaps

PNG = b"\x89PNG\r\n\x1a\n"


def test_figures_are_pngs_with_one_area_per_cell(synthetic: tuple[Any, Any, dict]) -> None:
    _, log, report = synthetic
    _, records = read_rollout_log(log)
    figures = [
        heatmaps.failure_rate_heatmap(report),
        heatmaps.llr_heatmap(report),
        heatmaps.top_view_figure(report, records),
    ]
    for figure in figures:
        assert figure.png.startswith(PNG)
        assert figure.width > 300 and figure.height > 300
        assert len(figure.areas) == 49
        for area in figure.areas:
            assert 0 <= area.x0 < area.x1 <= figure.width
            assert 0 <= area.y0 < area.y1 <= figure.height
    # row 0 is the smallest y: drawn lowest, i.e. the largest pixel row
    areas = {(a.row, a.col): a for a in figures[0].areas}
    assert areas[(0, 0)].y0 > areas[(6, 0)].y0
    assert areas[(0, 6)].x0 > areas[(0, 0)].x0


def test_top_view_with_a_scene_image(synthetic: tuple[Any, Any, dict]) -> None:
    np = pytest.importorskip("numpy")
    _, _, report = synthetic
    image = np.full((64, 64, 3), 200, dtype=np.uint8)
    figure = heatmaps.top_view_figure(report, None, top_view=image, extent=(-0.5, 0.5, -0.5, 0.5))
    assert figure.png.startswith(PNG)


def test_colour_scales_are_fixed() -> None:
    assert heatmaps.cmap_hex(heatmaps.FR_CMAP, 0.0) != heatmaps.cmap_hex(heatmaps.FR_CMAP, 1.0)
    assert heatmaps.cmap_hex(heatmaps.FR_CMAP, 2.0) == heatmaps.cmap_hex(heatmaps.FR_CMAP, 1.0)
    assert heatmaps.llr_scale({"grid": 1, "cells": [], "scan": {"critical_llr": 6.0}}) == 6.0


def test_title_names_policy_scene_seed_grid() -> None:
    line = heatmaps.title_line({"seed": 3, "grid": 7}, {"policy": "ckpt", "scene": "tabletop"})
    assert line == "policy ckpt · scene tabletop · seed 3 · grid 7x7"


def test_missing_matplotlib_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(PbsMissingExtraError, match=r"pytest-pbs\[report\]"):
        heatmaps.matplotlib_module()


def test_figures_still_draw_after_an_in_process_pytest_run_that_drew(
    pytester: pytest.Pytester, synthetic: tuple[Any, Any, dict]
) -> None:
    # An in-process pytester run drops the modules first imported inside it; matplotlib modules
    # imported again afterwards must not be mixed with the dropped ones (tests/conftest.py
    # imports the drawing stack up front for that reason).
    heatmaps.cmap_hex("viridis", 0.5)
    pytester.makepyfile(
        """
        from pytest_pbs.report.heatmaps import new_figure

        def test_draw():
            fig = new_figure(2, 2)
            fig.add_subplot().imshow([[0, 1], [1, 0]])
            fig.canvas.draw()
        """
    )
    pytester.runpytest_inprocess("-p", "no:pbs", "-p", "no:xdist").assert_outcomes(passed=1)
    _, _, report = synthetic
    assert heatmaps.failure_rate_heatmap(report).png.startswith(PNG)
