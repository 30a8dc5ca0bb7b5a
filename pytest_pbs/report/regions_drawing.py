"""Selected regions drawn on a map: outlines in world coordinates, their labels and, for a
mixed-resolution report (strategy ``refine``), the leaves below the grid.

Every function draws on a matplotlib ``Axes`` it is given (matplotlib is imported by the
caller, :mod:`pytest_pbs.report.heatmaps`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from pytest_pbs.core.documents import ReportJson
from pytest_pbs.report.style import EMPTY_COLOR, LITERAL, REGION_COLOR, ink_on

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.colors import Colormap, Normalize

    from pytest_pbs.core.documents import LeafRegionJson, RegionJson

__all__ = ["draw_leaf_rates", "draw_regions", "refined"]


def draw_regions(
    ax: Axes, report: Mapping[str, Any], *, label: bool = True, fill: bool = False
) -> None:
    """Outline every region of ``report`` (world bounds) and label it ``R<id>``."""
    from matplotlib import patheffects
    from matplotlib.patches import Rectangle

    halo: list[patheffects.AbstractPathEffect] = [
        patheffects.withStroke(linewidth=5.5, foreground="#111111")
    ]
    if refined(report):
        _draw_leaf_regions(ax, report, label=label, fill=fill)
        return
    for region in report.get("regions") or []:
        x0, x1, y0, y1 = (float(v) for v in region["bounds"])
        rect = Rectangle(
            (x0, y0),
            x1 - x0,
            y1 - y0,
            fill=False,
            edgecolor=REGION_COLOR,
            linewidth=3.0,
            zorder=5,
        )
        rect.set_path_effects(halo)
        ax.add_patch(rect)
        if fill:
            ax.add_patch(
                Rectangle((x0, y0), x1 - x0, y1 - y0, color=REGION_COLOR, alpha=0.18, zorder=3)
            )
        if label:
            _region_label(ax, region)


def _region_label(ax: Axes, region: RegionJson | LeafRegionJson) -> None:
    """``R<id>`` in the top-left corner of a region's world bounds."""
    x0, _, _, y1 = (float(v) for v in region["bounds"])
    ax.text(
        x0,
        y1,
        f"R{region['id']}",
        color="#111111",
        fontsize=9,
        fontweight="bold",
        ha="left",
        va="top",
        zorder=6,
        bbox={"facecolor": REGION_COLOR, "edgecolor": "#111111", "pad": 1.5},
        **LITERAL,
    )


def refined(report: Mapping[str, Any]) -> bool:
    """Whether the report holds a mixed-resolution selection (leaves below the grid)."""
    return bool(report.get("leaves")) and any(int(e["level"]) > 0 for e in report["leaves"])


def _draw_leaf_regions(
    ax: Axes,
    report: Mapping[str, Any],
    *,
    label: bool,
    fill: bool,
) -> None:
    """Outline each leaf region along its leaves' outer edges, at the finest level sampled."""
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Rectangle

    xmin, xmax, ymin, ymax = (float(v) for v in report["workspace"])
    size = int(report["resolution"]["finest_grid"])
    depth = int(report["resolution"]["depth"])
    dx, dy = (xmax - xmin) / size, (ymax - ymin) / size
    for region in report.get("leaf_regions") or []:
        inside = np.zeros((size, size), dtype=bool)
        for level, row, col in region["leaves"]:
            span = 1 << (depth - int(level))
            inside[row * span : (row + 1) * span, col * span : (col + 1) * span] = True
            if fill:
                x0, y0 = xmin + col * span * dx, ymin + row * span * dy
                ax.add_patch(
                    Rectangle(
                        (x0, y0), span * dx, span * dy, color=REGION_COLOR, alpha=0.18, zorder=3
                    )
                )
        segments = _outline(inside, (xmin, ymin), (dx, dy))
        # the dark halo under the whole outline, then the colour: joints stay clean
        for colour, width, z in (("#111111", 5.5, 5.0), (REGION_COLOR, 3.0, 5.1)):
            ax.add_collection(
                LineCollection(
                    segments, colors=colour, linewidths=width, zorder=z, capstyle="projecting"
                )
            )
        if label:
            _region_label(ax, region)


def _outline(
    inside: np.ndarray, origin: tuple[float, float], step: tuple[float, float]
) -> list[list[tuple[float, float]]]:
    """The world segments of every edge between a cell of ``inside`` and one outside it."""
    (xmin, ymin), (dx, dy) = origin, step
    padded = np.pad(inside, 1)
    segments = []
    for r, c in zip(*np.nonzero(inside), strict=True):
        x0, y0 = xmin + c * dx, ymin + r * dy
        if not padded[r, c + 1]:  # row below (smaller y)
            segments.append([(x0, y0), (x0 + dx, y0)])
        if not padded[r + 2, c + 1]:
            segments.append([(x0, y0 + dy), (x0 + dx, y0 + dy)])
        if not padded[r + 1, c]:
            segments.append([(x0, y0), (x0, y0 + dy)])
        if not padded[r + 1, c + 2]:
            segments.append([(x0 + dx, y0), (x0 + dx, y0 + dy)])
    return segments


def draw_leaf_rates(ax: Axes, report: ReportJson, colormap: Colormap, norm: Normalize) -> None:
    """Paint the leaves below the grid with their own failure rate, over the coarse cells."""
    from matplotlib.patches import Rectangle

    for leaf in report["leaves"]:
        if int(leaf["level"]) == 0:
            continue
        x0, x1, y0, y1 = (float(v) for v in leaf["bounds"])
        fr = leaf.get("fr")
        face = EMPTY_COLOR if fr is None else colormap(norm(float(fr)))
        ax.add_patch(
            Rectangle(
                (x0, y0),
                x1 - x0,
                y1 - y0,
                facecolor=face,
                edgecolor="white",
                linewidth=0.3,
                zorder=2,
            )
        )
        if fr is not None:
            ax.text(
                (x0 + x1) / 2,
                (y0 + y1) / 2,
                f"{100 * float(fr):.0f}%\n{int(leaf['n'])}",
                ha="center",
                va="center",
                fontsize=5,
                color=ink_on(colormap(norm(float(fr)))),
                zorder=2.5,
            )
