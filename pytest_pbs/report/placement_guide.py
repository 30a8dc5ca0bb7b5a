"""The printable placement guide of a demo-collection manifest (``<stem>.placement.png``).

The table's top view with the workspace grid, the manifest's regions and every position as a
numbered marker, beside the list of numbers with their world coordinates and seeds, for a
person placing the distractor by hand (:mod:`pytest_pbs.report.manifest` builds the manifest).
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pytest_pbs.core.files import atomic_writer

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure as MplFigure

    from pytest_pbs.core.documents import ManifestPositionJson
    from pytest_pbs.core.topview import TopView
    from pytest_pbs.sim.base import Scene

__all__ = ["write_placement_guide"]


def _zoom_to_regions(ax: Axes, manifest: Mapping[str, Any], extent: Sequence[float] | None) -> None:
    """Limit the view to the regions, padded by one cell (at least 5 cm) on every side."""
    regions = manifest.get("regions") or []
    if not regions:
        return
    x0 = min(float(r["bounds"][0]) for r in regions)
    x1 = max(float(r["bounds"][1]) for r in regions)
    y0 = min(float(r["bounds"][2]) for r in regions)
    y1 = max(float(r["bounds"][3]) for r in regions)
    xmin, xmax, ymin, ymax = (float(v) for v in manifest["workspace"])
    n = int(manifest["grid"])
    pad = max(0.05, (xmax - xmin) / n, (ymax - ymin) / n)
    half = max(x1 - x0, y1 - y0) / 2 + pad
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy - half, cy + half)
    ax.grid(True, color="#00000030", linewidth=0.5)


def write_placement_guide(
    manifest: Mapping[str, Any], scene: Scene | TopView | None, path: str | Path, *, size: int = 768
) -> Path:
    """Draw the printable placement guide (``<stem>.placement.png``).

    The table's top view (``scene.top_view``; a plain canvas when ``scene`` is ``None``) with
    the workspace grid, the regions, and every manifest position as a numbered marker, beside a
    list of the numbers with their world coordinates and seeds.

    Parameters
    ----------
    manifest
        A manifest from :func:`build_manifest`.
    scene
        The scene the demos are collected in, for its top view.
    path
        Output PNG file.
    size
        Pixel side of the top view rendered from the scene.

    Raises
    ------
    PbsMissingExtraError
        If matplotlib (extra ``report``) is not installed.
    """
    from pytest_pbs.report import heatmaps

    heatmaps.matplotlib_module()
    report_like = _guide_report(manifest)
    top_view = extent = None
    if scene is not None:
        top_view, extent = heatmaps.scene_top_view(scene, size)
    positions = list(manifest["positions"])
    fig = heatmaps.new_figure(11.0, 8.0)
    ax = fig.add_axes((0.06, 0.08, 0.62, 0.78))  # room above for a title of up to 4 lines
    heatmaps.draw_top_view(ax, report_like, top_view, extent)
    heatmaps.draw_regions(ax, report_like, fill=True)
    _zoom_to_regions(ax, manifest, extent)
    _draw_numbered_positions(ax, positions)
    _guide_titles(fig, ax, manifest)
    _position_listing(fig, positions)
    with atomic_writer(path, "wb") as stream:
        fig.savefig(stream, format="png", dpi=heatmaps.DPI * 1.5)
    return Path(path)


def _guide_report(manifest: Mapping[str, Any]) -> dict[str, object]:
    """The report fields the figures draw a manifest's grid and regions from."""
    report_like: dict[str, object] = {
        "grid": manifest["grid"],
        "workspace": manifest["workspace"],
        "regions": manifest["regions"],
    }
    leaf_lists = [r["leaves"] for r in manifest["regions"] if r.get("leaves")]
    if leaf_lists:  # a mixed-resolution manifest: outline the regions' own leaves
        depth = max(int(leaf[0]) for leaves in leaf_lists for leaf in leaves)
        report_like["resolution"] = {
            "depth": depth,
            "finest_grid": int(manifest["grid"]) << depth,
            "max_level": depth,
        }
        report_like["leaves"] = [
            {"level": int(a), "row": int(b), "col": int(c)}
            for leaves in leaf_lists
            for a, b, c in leaves
        ]
        report_like["leaf_regions"] = manifest["regions"]
    return report_like


def _draw_numbered_positions(ax: Axes, positions: Sequence[ManifestPositionJson]) -> None:
    """Every position as a yellow dot with its number beside it."""
    from matplotlib import patheffects

    halo = [patheffects.withStroke(linewidth=2.5, foreground="white")]
    if positions:  # one collection for every marker: 40 one-point scatters took 0.1 s to draw
        ax.scatter(
            [p["x"] for p in positions],
            [p["y"] for p in positions],
            s=36,
            marker="o",
            c="#ffdd00",
            edgecolors="black",
            zorder=7,
        )
    for p in positions:
        ax.annotate(
            str(p["id"]),
            (p["x"], p["y"]),
            xytext=(4, 4),
            textcoords="offset points",
            fontsize=8,
            fontweight="bold",
            color="black",
            zorder=8,
            path_effects=halo,
        )


def _guide_titles(fig: MplFigure, ax: Axes, manifest: Mapping[str, object]) -> None:
    """The guide's title, and under it the scene, policy, seed and what to do."""
    from pytest_pbs.report import heatmaps

    title = "Distractor placement guide"
    policy = manifest.get("policy")
    if policy and ("/" in str(policy) or os.sep in str(policy)):
        policy = Path(str(policy)).name  # a checkpoint folder: its name, not a machine path
    who = " · ".join(
        str(v) for v in (manifest.get("scene"), policy, f"seed {manifest.get('seed')}") if v
    )
    how = (
        f"“{manifest.get('instruction') or ''}” — place the distractor's centre on the "
        "numbered dot, then record one successful demo (view zoomed on the regions)"
    )
    fig.suptitle(title, fontsize=14, fontweight="bold", x=0.37, y=0.97)
    # Wrapped to the axes' width (about 105 characters of 8.5 pt on its 6.8 in): a centred
    # one-line title wider than the axes was clipped at the figure's left edge.
    ax.set_title(
        "\n".join([*textwrap.wrap(who, 105), *textwrap.wrap(how, 105)]),
        fontsize=8.5,
        color="#333333",
        **heatmaps.LITERAL,
    )


def _position_listing(fig: MplFigure, positions: Sequence[ManifestPositionJson]) -> None:
    """The list of numbers with their world coordinates, cells and seeds, right of the view."""
    listing = fig.add_axes((0.71, 0.04, 0.28, 0.90))
    listing.axis("off")
    lines = ["  #      x (m)     y (m)   cell   seed"]
    lines += [
        f"{p['id']:>3}  {p['x']:+.4f}  {p['y']:+.4f}  r{p['cell'][0]}c{p['cell'][1]}  {p['seed']}"
        for p in positions
    ]
    if not positions:
        lines.append("(no positions: no region selected)")
    per_column = 58
    listing.text(
        0.0,
        1.0,
        "\n".join(lines[:per_column]) + ("\n…" if len(lines) > per_column else ""),
        family="monospace",
        fontsize=7.5 if len(lines) <= 45 else 6.2,
        va="top",
        ha="left",
        transform=listing.transAxes,
    )
