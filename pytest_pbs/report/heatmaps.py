"""Heatmaps of a report as PNG images (matplotlib, Agg backend, imported lazily).

Three figures share one set of colour conventions (:mod:`pytest_pbs.report.style`, named here
too: :data:`FR_CMAP` with a fixed 0..1 scale for failure rates, :data:`LLR_CMAP` for LLRs,
:data:`REGION_COLOR` for the outline of every selected region (drawn by
:mod:`pytest_pbs.report.regions_drawing`), :data:`OUTCOME_COLORS` for rollout outcomes):

- :func:`failure_rate_heatmap`: cell failure rate, regions outlined;
- :func:`llr_heatmap`: cell LLR, regions outlined;
- :func:`top_view_figure`: the scene's top view of the table (or a plain canvas), the workspace
  grid, every rollout position coloured by outcome and the regions in world coordinates.

Each returns a :class:`Figure` holding the PNG bytes and, per grid cell, its pixel rectangle in
the PNG, so the HTML report can lay hover titles (Wilson intervals) over the image.
matplotlib is the ``report`` extra; without it :class:`PbsMissingExtraError` is raised.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, TypedDict

import numpy as np

from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.errors import PbsMissingExtraError
from pytest_pbs.report.regions_drawing import draw_leaf_rates, draw_regions, refined
from pytest_pbs.report.style import (
    DPI,
    EMPTY_COLOR,
    FR_CMAP,
    LITERAL,
    LLR_CMAP,
    OUTCOME_COLORS,
    REGION_COLOR,
    ink_on,
)

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure as MplFigure

    from pytest_pbs.core.topview import TopView, TopViewSource

__all__ = [  # the conventions of report.style and report.regions_drawing are named here too
    "DPI",
    "EMPTY_COLOR",
    "FR_CMAP",
    "LITERAL",
    "LLR_CMAP",
    "OUTCOME_COLORS",
    "REGION_COLOR",
    "CellArea",
    "Figure",
    "cmap_hex",
    "draw_regions",
    "draw_top_view",
    "failure_rate_heatmap",
    "llr_heatmap",
    "llr_scale",
    "matplotlib_module",
    "new_figure",
    "scene_top_view",
    "title_line",
    "top_view_figure",
]


@dataclass(frozen=True)
class CellArea:
    """Pixel rectangle of one grid cell in a figure's PNG (origin top-left).

    Attributes
    ----------
    row, col : int
        The cell.
    x0, y0, x1, y1 : float
        Left, top, right and bottom edges in PNG pixels.
    """

    row: int
    col: int
    x0: float
    y0: float
    x1: float
    y1: float


@dataclass(frozen=True)
class Figure:
    """One rendered figure.

    Attributes
    ----------
    png : bytes
        The PNG image.
    width, height : int
        Its size in pixels.
    areas : tuple of CellArea
        Pixel rectangle of every grid cell (empty when the figure has no grid).
    alt : str
        A text alternative for the image.
    """

    png: bytes
    width: int
    height: int
    areas: tuple[CellArea, ...] = ()
    alt: str = ""


def matplotlib_module() -> ModuleType:
    """Import matplotlib with the Agg backend, or raise :class:`PbsMissingExtraError`."""
    try:
        import matplotlib
    except ImportError:
        raise PbsMissingExtraError("matplotlib", "report") from None
    matplotlib.use("Agg", force=False)
    return matplotlib


def new_figure(width_in: float, height_in: float) -> MplFigure:
    """A matplotlib figure on an Agg canvas (no pyplot, no global state)."""
    matplotlib_module()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure as MplFigure

    fig = MplFigure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def cmap_hex(name: str, value: float) -> str:
    """The colour of ``value`` in ``[0, 1]`` on colormap ``name`` as ``#rrggbb``."""
    matplotlib_module()
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    cmap = colormaps[name]
    return str(to_hex(cmap(min(max(float(value), 0.0), 1.0))))


def title_line(report: Mapping[str, object], title_meta: Mapping[str, object] | None = None) -> str:
    """``policy · scene · seed · grid`` for figure titles (unknown parts are left out)."""
    meta = {**report, **(title_meta or {})}
    parts = []
    for key in ("policy", "scene"):
        value = meta.get(key)
        if value:
            parts.append(f"{key} {value}")
    if meta.get("seed") is not None:
        parts.append(f"seed {meta['seed']}")
    grid = meta.get("grid")
    if grid is not None:
        parts.append(f"grid {grid}x{grid}")
    return " · ".join(parts)


def _grid_arrays(report: ReportJson) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(fr, llr, n)`` as ``N x N`` arrays (row 0 = smallest y); NaN where a cell has no data."""
    n_side = int(report["grid"])
    fr = np.full((n_side, n_side), np.nan)
    llr = np.full((n_side, n_side), np.nan)
    counts = np.zeros((n_side, n_side), dtype=int)
    for cell in report["cells"]:
        row, col = int(cell["row"]), int(cell["col"])
        counts[row, col] = int(cell.get("n") or 0)
        if cell.get("n"):
            rate = cell.get("fr")
            fr[row, col] = float(rate) if rate is not None else np.nan
            llr[row, col] = float(cell["llr"]) if cell.get("llr") is not None else np.nan
    return fr, llr, counts


def _cell_edges(report: Mapping[str, object]) -> tuple[np.ndarray, np.ndarray]:
    """The cells' edges in x and y from a report's (or a manifest's) grid and workspace."""
    workspace, grid = report["workspace"], report["grid"]
    if not isinstance(workspace, (list, tuple)) or not isinstance(grid, (int, float, str)):
        raise TypeError(
            f"a map needs a workspace list and a grid size, got {workspace!r}, {grid!r}"
        )
    xmin, xmax, ymin, ymax = (float(v) for v in workspace)
    n_side = int(grid)
    return np.linspace(xmin, xmax, n_side + 1), np.linspace(ymin, ymax, n_side + 1)


def _finish(fig: MplFigure, ax: Axes | None, report: ReportJson | None, alt: str) -> Figure:
    """Render to PNG and compute every cell's pixel rectangle."""
    fig.canvas.draw()
    width, height = (round(v) for v in fig.canvas.get_width_height())
    areas: list[CellArea] = []
    if ax is not None and report is not None:
        xs, ys = _cell_edges(report)
        n_side = int(report["grid"])
        for row in range(n_side):
            for col in range(n_side):
                (px0, py0), (px1, py1) = ax.transData.transform(
                    [(xs[col], ys[row]), (xs[col + 1], ys[row + 1])]
                )
                areas.append(
                    CellArea(
                        row,
                        col,
                        float(min(px0, px1)),
                        float(height - max(py0, py1)),
                        float(max(px0, px1)),
                        float(height - min(py0, py1)),
                    )
                )
    # Encode the canvas drawn above: ``savefig`` would draw the whole figure a second time.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    canvas = fig.canvas
    assert isinstance(canvas, FigureCanvasAgg)  # new_figure() attaches one
    buffer = io.BytesIO()
    pixels = np.asarray(canvas.buffer_rgba())  # type: ignore[no-untyped-call]
    Image.fromarray(pixels).save(buffer, format="png")
    return Figure(buffer.getvalue(), width, height, tuple(areas), alt)


def _cell_axes(ax: Axes, report: ReportJson) -> None:
    """Ticks at cell centres labelled ``c0..``/``r0..``, world extent in the axis labels."""
    xs, ys = _cell_edges(report)
    n_side = int(report["grid"])
    ax.set_xticks((xs[:-1] + xs[1:]) / 2, [f"c{c}" for c in range(n_side)], fontsize=8)
    ax.set_yticks((ys[:-1] + ys[1:]) / 2, [f"r{r}" for r in range(n_side)], fontsize=8)
    ax.set_xlim(xs[0], xs[-1])
    ax.set_ylim(ys[0], ys[-1])
    ax.set_xlabel(f"x  {xs[0]:.3f} … {xs[-1]:.3f} m", fontsize=9)
    ax.set_ylabel(f"y  {ys[0]:.3f} … {ys[-1]:.3f} m  (row 0 = smallest y)", fontsize=9)
    ax.set_aspect("equal")
    ax.tick_params(length=0)


def _value_map(
    report: ReportJson,
    values: np.ndarray,
    counts: np.ndarray,
    *,
    cmap: str,
    vmax: float,
    label: str,
    heading: str,
    title_meta: Mapping[str, object] | None,
    text: Callable[[float, int], str],
    leaf_rates: bool = False,
) -> Figure:
    """One map of per-cell ``values`` on ``cmap`` from 0 to ``vmax``, each cell labelled."""
    matplotlib_module()
    from matplotlib import colormaps
    from matplotlib.colors import Normalize

    xs, ys = _cell_edges(report)
    fig = new_figure(5.6, 5.0)
    ax = fig.add_axes((0.14, 0.12, 0.68, 0.74))
    colormap = colormaps[cmap].with_extremes(bad=EMPTY_COLOR)
    mesh = ax.pcolormesh(
        xs,
        ys,
        np.ma.masked_invalid(values),  # type: ignore[no-untyped-call]
        cmap=colormap,
        vmin=0.0,
        vmax=vmax,
        edgecolors="white",
        linewidth=0.6,
    )
    norm = mesh.norm
    assert isinstance(norm, Normalize)  # vmin and vmax given: a linear Normalize
    refined_cells: set[tuple[int, int]] = set()
    if leaf_rates and refined(report):
        draw_leaf_rates(ax, report, colormap, norm)
        refined_cells = {
            (int(e["row"]) >> int(e["level"]), int(e["col"]) >> int(e["level"]))
            for e in report["leaves"]
            if int(e["level"]) > 0
        }
    _label_cells(ax, report, (values, counts), lambda v: colormap(norm(v)), text, refined_cells)
    draw_regions(ax, report)
    _cell_axes(ax, report)
    colorbar_ax = fig.add_axes((0.85, 0.12, 0.03, 0.74))
    fig.colorbar(mesh, cax=colorbar_ax, label=label)
    fig.suptitle(heading, fontsize=12, fontweight="bold", y=0.975)
    ax.set_title(title_line(report, title_meta), fontsize=8.5, color="#444444", **LITERAL)
    return _finish(fig, ax, report, heading)


def _label_cells(
    ax: Axes,
    report: ReportJson,
    grids: tuple[np.ndarray, np.ndarray],
    colour_of: Callable[[float], Sequence[float]],
    text: Callable[[float, int], str],
    skip: Collection[tuple[int, int]],
) -> None:
    """Write ``text(value, n)`` in every cell but ``skip``, in ink that reads on its colour."""
    xs, ys = _cell_edges(report)
    values, counts = grids
    n_side = int(report["grid"])
    for row in range(n_side):
        for col in range(n_side):
            if (row, col) in skip:
                continue
            value = values[row, col]
            cx, cy = (xs[col] + xs[col + 1]) / 2, (ys[row] + ys[row + 1]) / 2
            if math.isnan(value):
                ax.text(cx, cy, "–", ha="center", va="center", fontsize=9, color="#666666")
                continue
            ax.text(
                cx,
                cy,
                text(value, counts[row, col]),
                ha="center",
                va="center",
                fontsize=8 if n_side <= 9 else 6,
                color=ink_on(colour_of(value)),
            )


def failure_rate_heatmap(
    report: ReportJson, title_meta: Mapping[str, object] | None = None
) -> Figure:
    """Cell failure rate (fixed 0..1 scale of :data:`FR_CMAP`), selected regions outlined.

    Parameters
    ----------
    report
        A report dict (docs/method.md §6).
    title_meta
        ``policy``, ``scene``, ``seed``, ``grid`` for the title, overriding the report's.
    """
    fr, _, counts = _grid_arrays(report)
    return _value_map(
        report,
        fr,
        counts,
        cmap=FR_CMAP,
        vmax=1.0,
        label="failure rate",
        heading="Failure rate per cell",
        title_meta=title_meta,
        text=lambda value, n: f"{100 * value:.0f}%\nn={n}",
        leaf_rates=True,
    )


def llr_scale(report: ReportJson) -> float:
    """Upper end of the LLR colour scale: the largest cell LLR or the scan's critical LLR."""
    _, llr, _ = _grid_arrays(report)
    finite = llr[np.isfinite(llr)]
    top = float(finite.max()) if finite.size else 0.0
    scan = report.get("scan") or {}
    critical = scan.get("critical_llr")
    if isinstance(critical, (int, float)):  # the scan section writes a number or null
        top = max(top, float(critical))
    return top if top > 0 else 1.0


def llr_heatmap(report: ReportJson, title_meta: Mapping[str, object] | None = None) -> Figure:
    """Cell LLR (:data:`LLR_CMAP`, 0 to :func:`llr_scale`), selected regions outlined.

    Parameters
    ----------
    report
        A report dict (docs/method.md §6).
    title_meta
        As for :func:`failure_rate_heatmap`.
    """
    _, llr, counts = _grid_arrays(report)
    return _value_map(
        report,
        llr,
        counts,
        cmap=LLR_CMAP,
        vmax=llr_scale(report),
        label="cell LLR",
        heading="Cell log-likelihood ratio",
        title_meta=title_meta,
        text=lambda value, n: f"{value:.1f}",
    )


def draw_top_view(
    ax: Axes,
    report: Mapping[str, object],
    top_view: np.ndarray | None,
    extent: Sequence[float] | None,
) -> None:
    """Background (the scene's top view or a plain table) and the workspace grid on ``ax``."""
    xs, ys = _cell_edges(report)
    if top_view is not None and extent is not None:
        fx0, fx1, fy0, fy1 = (float(v) for v in extent)
        ax.imshow(top_view, extent=(fx0, fx1, fy0, fy1), origin="upper", interpolation="bilinear")
        # the workspace with a quarter of its size around it: big enough to read, with context
        padx, pady = 0.25 * (xs[-1] - xs[0]), 0.25 * (ys[-1] - ys[0])
        ex0, ex1 = max(fx0, xs[0] - padx), min(fx1, xs[-1] + padx)
        ey0, ey1 = max(fy0, ys[0] - pady), min(fy1, ys[-1] + pady)
    else:
        width, height = xs[-1] - xs[0], ys[-1] - ys[0]
        ex0, ex1 = xs[0] - 0.08 * width, xs[-1] + 0.08 * width
        ey0, ey1 = ys[0] - 0.08 * height, ys[-1] + 0.08 * height
        ax.set_facecolor("#f3efe6")
    line = "white" if top_view is not None else "#a09a8c"
    for x in xs:
        ax.plot([x, x], [ys[0], ys[-1]], color=line, linewidth=0.8, alpha=0.9, zorder=2)
    for y in ys:
        ax.plot([xs[0], xs[-1]], [y, y], color=line, linewidth=0.8, alpha=0.9, zorder=2)
    ax.plot(
        [xs[0], xs[-1], xs[-1], xs[0], xs[0]],
        [ys[0], ys[0], ys[-1], ys[-1], ys[0]],
        color="#111111",
        linewidth=1.4,
        zorder=3,
    )
    ax.set_xlim(ex0, ex1)
    ax.set_ylim(ey0, ey1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)", fontsize=9)
    ax.set_ylabel("y (m)", fontsize=9)
    ax.tick_params(labelsize=8)


def top_view_figure(
    report: ReportJson,
    rollouts: Sequence[RolloutRecord] | None = None,
    *,
    top_view: np.ndarray | None = None,
    extent: Sequence[float] | None = None,
    title_meta: Mapping[str, object] | None = None,
) -> Figure:
    """The table from above: workspace grid, rollouts by outcome, regions in world coordinates.

    Parameters
    ----------
    report
        A report dict (docs/method.md §6).
    rollouts
        Rollout records to plot (``None`` or empty: only the grid and the regions).
    top_view
        The scene's ``top_view()`` image; ``None`` draws a plain canvas around the workspace.
    extent
        ``(xmin, xmax, ymin, ymax)`` covered by ``top_view`` (the scene's ``top_view_extent()``).
    title_meta
        As for :func:`failure_rate_heatmap`.
    """
    matplotlib_module()
    fig = new_figure(6.4, 6.2)
    ax = fig.add_axes((0.11, 0.17, 0.84, 0.72))
    draw_top_view(ax, report, top_view, extent)
    groups = _outcome_groups(rollouts)
    _scatter_outcomes(ax, groups)
    draw_regions(ax, report, fill=True)
    _outcome_legend(fig, groups)
    heading = "Where the policy fails: the table from above"
    fig.suptitle(heading, fontsize=12, fontweight="bold", y=0.975)
    ax.set_title(title_line(report, title_meta), fontsize=8.5, color="#444444", **LITERAL)
    return _finish(fig, ax, report, heading)


def _outcome_groups(
    rollouts: Sequence[RolloutRecord] | None,
) -> dict[str, list[RolloutRecord]]:
    """The rollouts by outcome: ``success``, ``failure``, ``error`` (in that order)."""
    records = list(rollouts or [])
    return {
        "success": [r for r in records if not r.is_error and not r.failed],
        "failure": [r for r in records if not r.is_error and r.failed],
        "error": [r for r in records if r.is_error],
    }


class _MarkerStyle(TypedDict, total=False):
    """The scatter keywords of one outcome's markers."""

    marker: str
    s: float
    alpha: float
    edgecolors: str
    linewidths: float


#: Marker style of each outcome in the top view.
_OUTCOME_STYLES: dict[str, _MarkerStyle] = {
    "success": {"marker": "o", "s": 14, "alpha": 0.8, "edgecolors": "white", "linewidths": 0.4},
    "failure": {"marker": "o", "s": 22, "alpha": 0.95, "edgecolors": "black", "linewidths": 0.5},
    "error": {"marker": "x", "s": 26, "alpha": 1.0, "linewidths": 1.4},
}


def _scatter_outcomes(ax: Axes, groups: Mapping[str, Sequence[RolloutRecord]]) -> None:
    """Every rollout position, coloured by outcome (failures and errors above successes)."""
    for name, group in groups.items():
        if group:
            ax.scatter(
                [r.x for r in group],
                [r.y for r in group],
                c=OUTCOME_COLORS[name],
                zorder=4 if name != "success" else 3.5,
                **_OUTCOME_STYLES[name],
            )


def _outcome_legend(fig: MplFigure, groups: Mapping[str, Sequence[RolloutRecord]]) -> None:
    """The legend under the top view: each outcome with its count, and the region outline."""
    from matplotlib.lines import Line2D

    handles = [
        Line2D(
            [],
            [],
            marker="o",
            linestyle="",
            markersize=6,
            markerfacecolor=OUTCOME_COLORS[name],
            markeredgecolor="black" if name == "failure" else "white",
            label=f"{name} ({len(group)})",
        )
        for name, group in groups.items()
        if name != "error" or group
    ]
    if groups["error"]:
        handles[-1] = Line2D(
            [],
            [],
            marker="x",
            linestyle="",
            markersize=6,
            color=OUTCOME_COLORS["error"],
            label=f"error ({len(groups['error'])})",
        )
    handles.append(Line2D([], [], color=REGION_COLOR, linewidth=3, label="blind-spot region"))
    fig.legend(
        handles=handles,
        loc="lower center",
        ncol=len(handles),
        fontsize=8.5,
        frameon=False,
        bbox_to_anchor=(0.5, 0.01),
    )


def scene_top_view(
    scene: TopViewSource | TopView, size: int = 512
) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """``(image, extent)`` of a scene's top view of the table (or of a shipped :class:`TopView`).

    A scene that was never reset renders an all-black top view (its state was never forwarded);
    it is then reset with the distractor removed (``reset(None, seed=0)``) and rendered again.

    Parameters
    ----------
    scene
        A :class:`pytest_pbs.sim.base.Scene`.
    size
        Image side in pixels.
    """
    from pytest_pbs.core.topview import TopView

    view = scene if isinstance(scene, TopView) else TopView.from_scene(scene, size)
    return view.image, view.extent
