"""Reports of a pbs test with factors: ``<stem>.factors.json``, ``<stem>.factors.html``, terminal.

The JSON (``schemas/factors.schema.json``) holds the factor tests, which factors the blind
spots depend on, each level's map (cells, scan, regions: the report contract of
:func:`~pytest_pbs.report.json_report.report_dict`), the maps over pairs of continuous factors
and, per level combination, its own report and manifest file (the manifest lists that level's
demo positions). The HTML page has one small-multiples panel per factor: a failure-rate map per
level, all on the same colour scale, and the table of factor effects.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np

from pytest_pbs.core.confined import check_named_files
from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.factor_analysis import FactorAnalysis, FactorEffect
from pytest_pbs.core.factors import Level, level_id
from pytest_pbs.core.files import VERSIONS, atomic_write_text
from pytest_pbs.report.json_report import report_dict

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.collections import QuadMesh
    from matplotlib.colors import Colormap

__all__ = [
    "FACTORS_VERSION",
    "factor_summary_lines",
    "factors_dict",
    "render_factors_html",
    "write_factors_html",
]

#: Version of the factors JSON (bumped on incompatible changes).
FACTORS_VERSION = VERSIONS["factors"]


def _p(value: float) -> float:
    return float(f"{value:.6g}")


class _FactorTestJson(TypedDict):
    """One test of a factor (``any``, ``main``, ``interaction``): LR, its df and two p-values."""

    lr: float
    df: int
    p: float
    p_chi2: float


class _LevelReportJson(TypedDict):
    """One level of a factor with the report of its pooled rollouts."""

    level: Level
    report: ReportJson


class FactorEffectJson(TypedDict):
    """One entry of the factors JSON's ``effects`` (``schemas/factors.schema.json``)."""

    name: str
    kind: str
    levels: list[Level]
    any: _FactorTestJson
    main: _FactorTestJson
    interaction: _FactorTestJson
    p: float
    holm_p: float
    depends: bool
    strata: int
    replicates: int
    per_level: list[_LevelReportJson]


def _effect_json(effect: FactorEffect, alpha: float) -> FactorEffectJson:
    t = effect.test
    return {
        "name": effect.spec.name,
        "kind": effect.spec.kind,
        "levels": list(effect.spec.levels),
        "any": {"lr": _p(t.any_lr), "df": t.any_df, "p": _p(t.any_p), "p_chi2": _p(t.any_p_chi2)},
        "main": {
            "lr": _p(t.main_lr),
            "df": t.main_df,
            "p": _p(t.main_p),
            "p_chi2": _p(t.main_p_chi2),
        },
        "interaction": {
            "lr": _p(t.interaction_lr),
            "df": t.interaction_df,
            "p": _p(t.interaction_p),
            "p_chi2": _p(t.interaction_p_chi2),
        },
        "p": _p(effect.p),
        "holm_p": _p(effect.holm_p),
        "depends": effect.holm_p <= alpha,
        "strata": t.strata,
        "replicates": t.replicates,
        "per_level": [
            {"level": level.level, "report": report_dict(level.analysis)} for level in effect.levels
        ],
    }


def factors_dict(
    analysis: FactorAnalysis,
    *,
    test: str,
    combinations: Sequence[Mapping[str, object]],
    settings: Mapping[str, object],
) -> dict[str, object]:
    """The factors JSON of one test.

    Parameters
    ----------
    analysis
        What :func:`~pytest_pbs.core.factor_analysis.analyze_factors` returned.
    test
        The test key without the level part.
    combinations
        Per level combination: ``levels``, ``key``, ``n_rollouts``, ``fr``, ``scan_p``,
        ``passed`` and, when written, ``report`` / ``manifest`` file names.
    settings
        The test's settings JSON.
    """
    return {
        "version": FACTORS_VERSION,
        "test": test,
        "settings": dict(settings),
        "alpha": analysis.alpha,
        "depends_on": list(analysis.depends_on),
        "interacts_with_position": list(analysis.interacts),
        "effects": [_effect_json(e, analysis.alpha) for e in analysis.effects],
        "combinations": [dict(c) for c in combinations],
        "maps": [
            {"x": m.x.name, "y": m.y.name, "report": report_dict(m.analysis)} for m in analysis.maps
        ],
    }


def _fmt_p(value: float) -> str:
    return f"{value:.3g}" if value >= 0.001 else f"{value:.1e}"


def factor_summary_lines(doc: Mapping[str, Any]) -> list[str]:
    """The terminal summary's lines for one test with factors."""
    lines = [f"factors of {doc['test']}:"]
    for effect in doc["effects"]:
        frs = ", ".join(
            f"{_level_text(lv['level'])} {_pct(lv['report'].get('fr'))}"
            f" (scan p {_fmt_opt(lv['report'].get('scan_p'))})"
            for lv in effect["per_level"]
        )
        verdict = "CHANGES the failure rate" if effect["depends"] else "no significant effect"
        lines.append(
            f"  {effect['name']}: {verdict} (p={_fmt_p(effect['p'])}, Holm "
            f"{_fmt_p(effect['holm_p'])}; any p={_fmt_p(effect['any']['p'])}, main "
            f"p={_fmt_p(effect['main']['p'])}, by-position p={_fmt_p(effect['interaction']['p'])})"
        )
        lines.append(f"    FR by level: {frs}")
    expected = math.prod(len(effect["levels"]) for effect in doc["effects"])
    if len(doc["combinations"]) < expected:  # e.g. -k chose some: a level with no rollouts
        lines.append(
            f"  only {len(doc['combinations'])} of {expected} level combinations ran: a level "
            "without rollouts is compared with nothing"
        )
    depends = doc["depends_on"]
    if depends:
        where = [n for n in depends if n in doc["interacts_with_position"]]
        lines.append(
            f"  the blind spots depend on: {', '.join(depends)}"
            + (f" (and move with the position: {', '.join(where)})" if where else "")
        )
    else:
        lines.append(f"  the blind spots depend on none of the factors (at alpha {doc['alpha']})")
    return lines


def _level_text(value: Level) -> str:
    return level_id({"": value})[1:]


def _pct(value: object) -> str:
    return "-" if value is None else f"{100 * float(value):.1f}%"  # type: ignore[arg-type]


def _fmt_opt(value: object) -> str:
    return "-" if value is None else _fmt_p(float(value))  # type: ignore[arg-type]


# ---------------------------------------------------------------- HTML
def _fr_grid(report: ReportJson) -> tuple[np.ndarray, np.ndarray]:
    side = int(report["grid"])
    fr = np.full((side, side), np.nan)
    counts = np.zeros((side, side), dtype=int)
    for cell in report["cells"]:
        row, col = int(cell["row"]), int(cell["col"])
        counts[row, col] = int(cell.get("n") or 0)
        rate = cell.get("fr")
        if cell.get("n") and rate is not None:
            fr[row, col] = float(rate)
    return fr, counts


def small_multiples_png(
    panels: Sequence[tuple[str, ReportJson]],
    *,
    heading: str,
    axis_labels: tuple[str, str] = ("x (m)", "y (m)"),
) -> bytes:
    """One failure-rate map per panel, side by side, on one shared colour scale.

    Parameters
    ----------
    panels
        ``(title, report)`` per level; every report's ``cells``, ``grid``, ``workspace`` and
        ``regions`` are drawn (regions outlined).
    heading
        Figure title.
    axis_labels
        Labels of the maps' horizontal and vertical axes.
    """
    from pytest_pbs.report import heatmaps

    heatmaps.matplotlib_module()
    from matplotlib import colormaps

    grids = [_fr_grid(report)[0] for _, report in panels]
    finite = [g[np.isfinite(g)] for g in grids]
    top = max((float(v.max()) for v in finite if v.size), default=0.0)
    vmax = max(0.05, math.ceil(top * 20) / 20)  # one scale for every panel (5 % steps)
    count = len(panels)
    # laid out in inches: 0.75 left, 2.4 per panel + 0.35 gap, 0.9 for the colour bar
    panel, gap, left, right = 2.4, 0.35, 0.75, 0.9
    width_in = left + count * panel + (count - 1) * gap + right
    fig = heatmaps.new_figure(width_in, 3.4)
    colormap = colormaps[heatmaps.FR_CMAP].with_extremes(bad=heatmaps.EMPTY_COLOR)
    mesh = None
    for i, ((title, report), fr) in enumerate(zip(panels, grids, strict=True)):
        x0 = (left + i * (panel + gap)) / width_in
        ax = fig.add_axes((x0, 0.15, panel / width_in, 0.64))
        mesh = _fr_panel(ax, report, fr, colormap, vmax)
        ax.set_xlabel(axis_labels[0], fontsize=8, **heatmaps.LITERAL)
        if i == 0:
            ax.set_ylabel(axis_labels[1], fontsize=8, **heatmaps.LITERAL)
        ax.set_title(
            f"{title}\nFR {_pct(report.get('fr'))}, scan p {_fmt_opt(report.get('scan_p'))}",
            fontsize=8.5,
            **heatmaps.LITERAL,
        )
    if mesh is not None:
        cax = fig.add_axes(((width_in - right + 0.2) / width_in, 0.15, 0.12 / width_in, 0.64))
        fig.colorbar(mesh, cax=cax, label="failure rate")
    fig.suptitle(heading, fontsize=10.5, fontweight="bold", y=0.985, **heatmaps.LITERAL)
    figure = heatmaps._finish(fig, None, None, heading)
    return figure.png


def _fr_panel(
    ax: Axes, report: ReportJson, fr: np.ndarray, colormap: Colormap, vmax: float
) -> QuadMesh:
    """One level's failure-rate map on ``ax`` (regions outlined); the colour mesh it drew."""
    from pytest_pbs.report import heatmaps

    xmin, xmax, ymin, ymax = (float(v) for v in report["workspace"])
    side = int(report["grid"])
    xs, ys = np.linspace(xmin, xmax, side + 1), np.linspace(ymin, ymax, side + 1)
    mesh = ax.pcolormesh(
        xs,
        ys,
        np.ma.masked_invalid(fr),  # type: ignore[no-untyped-call]
        cmap=colormap,
        vmin=0.0,
        vmax=vmax,
        edgecolors="white",
        linewidth=0.4,
    )
    heatmaps.draw_regions(ax, report, label=False)
    ax.set_xlim(xs[0], xs[-1])
    ax.set_ylim(ys[0], ys[-1])
    ax.tick_params(labelsize=7, length=2)
    return mesh


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (
        f'<figure class="fig"><img src="data:image/png;base64,{data}" alt="{html.escape(alt)}">'
        "</figure>"
    )


def _effects_table(doc: Mapping[str, Any]) -> str:
    rows = [
        "<table><tr><th class=l>factor</th><th class=l>levels</th><th>any: LR (df)</th>"
        "<th>any p</th><th>main: LR (df)</th><th>main p</th><th>factor p</th><th>Holm p</th>"
        "<th>by-position: LR (df)</th><th>by-position p</th><th class=l>blind spot depends on it?"
        "</th></tr>"
    ]
    for e in doc["effects"]:
        levels = ", ".join(html.escape(_level_text(v)) for v in e["levels"])
        rows.append(
            f"<tr{' class=sel' if e['depends'] else ''}><td class=l>{html.escape(e['name'])}</td>"
            f"<td class=l>{levels}</td>"
            f"<td>{e['any']['lr']:.2f} ({e['any']['df']})</td><td>{_fmt_p(e['any']['p'])}</td>"
            f"<td>{e['main']['lr']:.2f} ({e['main']['df']})</td><td>{_fmt_p(e['main']['p'])}</td>"
            f"<td>{_fmt_p(e['p'])}</td><td>{_fmt_p(e['holm_p'])}</td>"
            f"<td>{e['interaction']['lr']:.2f} ({e['interaction']['df']})</td>"
            f"<td>{_fmt_p(e['interaction']['p'])}</td>"
            f"<td class=l>{'yes' if e['depends'] else 'no'}</td></tr>"
        )
    rows.append("</table>")
    return "".join(rows)


def _combinations_table(doc: Mapping[str, Any]) -> str:
    rows = [
        "<table><tr><th class=l>levels</th><th>rollouts</th><th>FR</th><th>scan p</th>"
        "<th class=l>verdict</th><th class=l>report</th><th class=l>manifest</th></tr>"
    ]
    for c in doc["combinations"]:
        report = c.get("html") or c.get("report")
        link = f'<a href="{html.escape(report)}">{html.escape(report)}</a>' if report else "-"
        manifest = html.escape(c.get("manifest") or "-")
        rows.append(
            f"<tr><td class=l>{html.escape(level_id(c['levels']))}</td><td>{c['n_rollouts']}</td>"
            f"<td>{_pct(c['fr'])}</td><td>{_fmt_opt(c['scan_p'])}</td>"
            f"<td class=l>{'PASS' if c['passed'] else 'FAIL'}</td><td class=l>{link}</td>"
            f"<td class=l>{manifest}</td></tr>"
        )
    rows.append("</table>")
    return "".join(rows)


def render_factors_html(doc: Mapping[str, Any]) -> str:
    """The self-contained factors page of one test (see the module docstring)."""
    from pytest_pbs.report.html_base import CSS as _CSS

    check_named_files(doc, "factors", f"factors JSON of {doc.get('test')}")  # links stay beside
    depends = doc["depends_on"]
    headline = (
        f"The blind spots depend on <b>{html.escape(', '.join(depends))}</b>"
        if depends
        else "The blind spots depend on none of the factors"
    ) + f" (Holm-adjusted permutation test at alpha {doc['alpha']})."
    parts = [
        "<!doctype html><html lang=en><head><meta charset=utf-8>",
        f"<title>factors: {html.escape(doc['test'])}</title><style>{_CSS}</style></head>",
        "<body><main>",
        f"<h1>{html.escape(doc['test'])}</h1>",
        '<p class="sub">positional blind spots crossed with factors (pytest-pbs)</p>',
        f'<p class="headline">{headline}</p>',
        "<h2>Factor effects</h2>",
        _effects_table(doc),
        '<p class="muted">any: the factor changes the failure rate somewhere (strata = grid '
        "cells crossed with the other factors' levels; stratified permutation p). main: the same "
        "log-odds shift everywhere (stratified permutation p). by-position: the shift differs "
        "between strata (conditional parametric bootstrap p). factor p = min(1, 2 min(any p, "
        "main p)), Holm across the factors. See docs/statistics.md.</p>",
    ]
    for effect in doc["effects"]:
        panels = [
            (f"{effect['name']}={_level_text(lv['level'])}", lv["report"])
            for lv in effect["per_level"]
        ]
        png = small_multiples_png(panels, heading=f"Failure rate per cell, by {effect['name']}")
        parts.append(f"<h2>By {html.escape(effect['name'])}</h2>")
        parts.append(_img(png, f"failure-rate maps per level of {effect['name']}"))
    for fmap in doc["maps"]:
        report = fmap["report"]
        png = small_multiples_png(
            [("every position pooled", report)],
            heading=f"{fmap['x']} x {fmap['y']}",
            axis_labels=(fmap["x"], fmap["y"]),
        )
        parts.append(f"<h2>Map over {html.escape(fmap['x'])} x {html.escape(fmap['y'])}</h2>")
        parts.append(_img(png, f"failure rate over {fmap['x']} and {fmap['y']}"))
    parts.append("<h2>Level combinations</h2>")
    parts.append(_combinations_table(doc))
    parts.append("</main></body></html>\n")
    return "".join(parts)


def write_factors_html(doc: Mapping[str, Any], path: str | Path) -> Path:
    """Write :func:`render_factors_html` atomically to ``path``."""
    return atomic_write_text(Path(path), render_factors_html(doc))
