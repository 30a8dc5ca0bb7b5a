"""Every text a user gives (policy and scene labels, the instruction, factor names and levels) is
drawn by matplotlib as written: ``$...$`` is not math text, and an unbalanced one does not stop
the HTML report, the placement guide or the factors page."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from pytest_pbs.report import heatmaps
from pytest_pbs.report.factors import small_multiples_png
from pytest_pbs.report.html import render_html_report
from pytest_pbs.report.manifest import build_manifest, write_placement_guide

#: Labels matplotlib's math text cannot parse (each raised ValueError and lost the figure).
BAD_MATH = ("$x^$", "policy $\\frac$ v2")


@pytest.fixture
def drawn(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[Any]]:
    """Spy: every matplotlib figure the report room makes (through ``heatmaps.new_figure``)."""
    figures: list[Any] = []
    make = heatmaps.new_figure

    def spy(width_in: float, height_in: float) -> Any:
        figures.append(make(width_in, height_in))
        return figures[-1]

    monkeypatch.setattr(heatmaps, "new_figure", spy)
    yield figures


def _dollar_texts(figures: list[Any]) -> list[Any]:
    from matplotlib.text import Text

    texts = [t for fig in figures for t in fig.findobj(Text) if "$" in t.get_text()]
    assert texts, "the labels were not drawn at all"
    return texts


def _assert_literal(figures: list[Any]) -> None:
    for text in _dollar_texts(figures):
        assert text.get_parse_math() is False, text.get_text()
        assert text.get_usetex() is False, text.get_text()


@pytest.mark.parametrize("label", BAD_MATH)
def test_html_report_draws_labels_with_dollars_literally(
    synthetic: tuple[Path, Path, dict[str, Any]], label: str, drawn: list[Any]
) -> None:
    _, _, report = synthetic
    page = render_html_report(report, title_meta={"policy": label, "scene": f"scene {label}"})
    assert page.count('src="data:image/png;base64,') == 3
    _assert_literal(drawn)


@pytest.mark.parametrize("label", BAD_MATH)
def test_placement_guide_draws_the_instruction_literally(
    synthetic: tuple[Path, Path, dict[str, Any]], label: str, tmp_path: Path, drawn: list[Any]
) -> None:
    _, _, report = synthetic
    manifest = build_manifest(
        report, scene_name=label, instruction=f"put {label} away", policy=label, feasible=None
    )
    path = write_placement_guide(manifest, None, tmp_path / "g.placement.png")
    assert path.read_bytes().startswith(b"\x89PNG")
    _assert_literal(drawn)


@pytest.mark.parametrize("label", BAD_MATH)
def test_factor_panels_draw_levels_and_names_literally(
    synthetic: tuple[Path, Path, dict[str, Any]], label: str, drawn: list[Any]
) -> None:
    _, _, report = synthetic
    png = small_multiples_png(
        [(f"d={label}", report), ("d=plain", report)],
        heading=f"Failure rate per cell, by {label}",
        axis_labels=(label, label),
    )
    assert png.startswith(b"\x89PNG")
    _assert_literal(drawn)
