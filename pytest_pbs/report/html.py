"""The HTML report of one pbs test (the index page over several is in
:mod:`pytest_pbs.report.index_page`).

One self-contained file per test (``<stem>.html``): no external CSS, JavaScript or images; the
figures of :mod:`pytest_pbs.report.heatmaps` are embedded as base64 PNG data URIs, with an SVG
overlay whose ``<title>`` elements carry each cell's Wilson interval on hover.

Order of the page: verdict and reasons, with the table seen from above beside them (where the
blind spot is); the summary numbers; the regions table; the heatmaps; the per-cell table; errors
(apart from failures); how to reproduce (command line, seed, package versions).
"""

from __future__ import annotations

import base64
import importlib.metadata
import platform
from collections import Counter
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pytest_pbs.core.documents import CellJson, ReportJson
from pytest_pbs.core.files import atomic_write_text
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.report import heatmaps

# the page's shared pieces, by the short names the page code uses
from pytest_pbs.report.html_base import CSS as _CSS
from pytest_pbs.report.html_base import SCRIPT as _SCRIPT
from pytest_pbs.report.html_base import bounds_text as _bounds
from pytest_pbs.report.html_base import escape as _e
from pytest_pbs.report.html_base import number as _num
from pytest_pbs.report.html_base import percent as _pct
from pytest_pbs.report.html_base import verdict_word as _verdict_word

if TYPE_CHECKING:  # pragma: no cover
    from pytest_pbs.core.topview import TopView
    from pytest_pbs.sim.base import Scene

#: Distributions whose versions the reproduce section lists (those installed).
VERSIONED = (
    "pytest-pbs",
    "pytest",
    "numpy",
    "scipy",
    "kneed",
    "matplotlib",
    "mujoco",
    "robosuite",
    "torch",
    "lerobot",
    "peft",
    "pytest-xdist",
)


def _wilson_text(cell: CellJson) -> str:
    n = int(cell.get("n") or 0)
    name = f"r{cell['row']}c{cell['col']}"
    if n == 0:
        why = "infeasible" if cell.get("feasible") is False else "no rollouts"
        errors = int(cell.get("n_errors") or 0)
        return f"{name}: {why}" + (f" ({errors} errors)" if errors else "")
    text = f"{name}: {cell['failures']}/{n} failed = {_pct(cell.get('fr'))}"
    wilson = cell.get("wilson")
    if wilson:
        text += f", Wilson 95% [{_pct(wilson[0])}, {_pct(wilson[1])}]"
    text += f"; LLR {_num(cell.get('llr'), 2)}"
    if cell.get("region") is not None:
        text += f"; region R{cell['region']}"
    return text


def figure_html(figure: heatmaps.Figure, report: ReportJson | None = None) -> str:
    """An ``<img>`` with the PNG as a data URI, plus a hover overlay of the cells' Wilson intervals.

    Parameters
    ----------
    figure
        A rendered figure.
    report
        The report whose cells the figure's areas refer to (``None``: no overlay).
    """
    data = base64.b64encode(figure.png).decode("ascii")
    parts = [
        '<figure class="fig">',
        f'<img src="data:image/png;base64,{data}" width="{figure.width}" '
        f'height="{figure.height}" alt="{_e(figure.alt)}">',
    ]
    if report is not None and figure.areas:
        cells = {(int(c["row"]), int(c["col"])): c for c in report["cells"]}
        parts.append(
            f'<svg viewBox="0 0 {figure.width} {figure.height}" preserveAspectRatio="none" '
            'xmlns="http://www.w3.org/2000/svg">'
        )
        for area in figure.areas:
            cell = cells.get((area.row, area.col))
            if cell is None:
                continue
            parts.append(
                f'<rect x="{area.x0:.1f}" y="{area.y0:.1f}" width="{area.x1 - area.x0:.1f}" '
                f'height="{area.y1 - area.y0:.1f}"><title>{_e(_wilson_text(cell))}</title></rect>'
            )
        parts.append("</svg>")
    parts.append("</figure>")
    return "".join(parts)


def _headline(report: ReportJson) -> str:
    regions = report.get("regions") or []
    if not regions:
        return (
            "No blind-spot region was selected: failures are spread over the table "
            f"(overall failure rate {_pct(report.get('fr'))})."
        )
    lines = []
    for region in regions:
        lines.append(
            f"<b>Blind spot R{_e(region['id'])}</b> at {_e(_bounds(region['bounds']))} "
            f"({len(region['cells'])} cell{'s' if len(region['cells']) != 1 else ''}): "
            f"the policy fails <b>{_pct(region.get('p_in'))}</b> of the time with the distractor "
            f"there, vs {_pct(region.get('p_out'))} elsewhere."
        )
    return "<br>".join(lines)


def _cards(report: Mapping[str, object]) -> str:
    scan = report.get("scan")
    critical = scan.get("critical_llr") if isinstance(scan, Mapping) else None
    items = [
        ("rollouts", _num(report.get("n_rollouts"))),
        ("failures", _num(report.get("failures"))),
        ("errors", _num(report.get("n_errors"))),
        ("failure rate FR", _pct(report.get("fr"))),
        ("region LLR", _num(report.get("region_llr"), 2)),
        ("scan p-value", _num(report.get("scan_p"), 3)),
        ("Moran's I", _num(report.get("morans_i"), 3)),
        ("Moran clustering p (one-sided)", _num(report.get("morans_p_clustering"), 3)),
        ("critical LLR", _num(critical, 2)),
        ("selection", _e(report.get("selection", "–"))),
        ("max window", _e(f"{report['max_window']}x{report['max_window']}"))
        if report.get("max_window")
        else ("max window", "–"),
    ]
    control = report.get("control")
    if isinstance(control, Mapping):
        items.append(("control arm FR", _pct(control.get("fr"))))
    return (
        '<div class="cards">'
        + "".join(
            f'<div class="card"><div class="v">{v}</div><div class="k">{_e(k)}</div></div>'
            for k, v in items
        )
        + "</div>"
    )


def _regions_table(report: ReportJson) -> str:
    regions = report.get("regions") or []
    if not regions:
        return '<p class="muted" id="regions">No region selected.</p>'
    rows = []
    for region in regions:
        cells = " ".join(f"r{r}c{c}" for r, c in region["cells"])
        n_in = region.get("n_in")
        failures_in = region.get("failures_in")
        counts = f" ({failures_in}/{n_in})" if n_in is not None else ""
        rows.append(
            f'<tr><td class="l"><span class="swatch" style="background:{heatmaps.REGION_COLOR}">'
            f'</span>R{_e(region["id"])}</td><td class="l">{_e(cells)}</td>'
            f'<td class="l">{_e(_bounds(region["bounds"]))}</td>'
            f"<td>{_num(region.get('llr'), 2)}</td>"
            f"<td>{_pct(region.get('p_in'))}{_e(counts)}</td><td>{_pct(region.get('p_out'))}</td></tr>"
        )
    return (
        '<table id="regions"><thead><tr><th class="l">region</th><th class="l">cells</th>'
        '<th class="l">world bounds</th><th>LLR</th><th>p_in (failures/n)</th><th>p_out</th>'
        "</tr></thead><tbody>" + "".join(rows) + "</tbody></table>"
    )


def _leaf_regions_table(report: ReportJson) -> str:
    """The regions below the grid (strategy ``refine``): the ones the figures outline."""
    if "leaf_regions" not in report:
        return ""
    regions = report.get("leaf_regions") or []
    resolution = report.get("resolution")
    finest = resolution.get("finest_grid") if resolution else None
    heading = (
        f'<h2>Regions below the grid</h2><p class="muted">Leaves down to a {_e(finest)} x '
        f"{_e(finest)} grid; the figures outline these. Leaves are L&lt;level&gt;:r&lt;row&gt;"
        "c&lt;col&gt; in that level's grid.</p>"
    )
    if not regions:
        return heading + '<p class="muted" id="leaf-regions">No region selected.</p>'
    rows = []
    for region in regions:
        leaves = " ".join(
            f"r{r}c{c}" if int(level) == 0 else f"L{level}:r{r}c{c}"
            for level, r, c in region["leaves"]
        )
        n_in = region.get("n_in")
        failures_in = region.get("failures_in")
        counts = f" ({failures_in}/{n_in})" if n_in is not None else ""
        rows.append(
            f'<tr><td class="l"><span class="swatch" style="background:{heatmaps.REGION_COLOR}">'
            f'</span>R{_e(region["id"])}</td><td class="l">{_e(leaves)}</td>'
            f'<td class="l">{_e(_bounds(region["bounds"]))}</td>'
            f"<td>{_num(region.get('llr'), 2)}</td>"
            f"<td>{_pct(region.get('p_in'))}{_e(counts)}</td><td>{_pct(region.get('p_out'))}</td></tr>"
        )
    return heading + (
        '<table id="leaf-regions"><thead><tr><th class="l">region</th><th class="l">leaves</th>'
        '<th class="l">world bounds</th><th>LLR</th><th>p_in (failures/n)</th><th>p_out</th>'
        "</tr></thead><tbody>" + "".join(rows) + "</tbody></table>"
    )


def _cells_table(report: ReportJson) -> str:
    rows = []
    cells = sorted(
        report["cells"], key=lambda c: (-(c.get("llr") or 0.0), -(c.get("fr") or 0.0), c["row"])
    )
    for cell in cells:
        wilson = cell.get("wilson")
        interval = f"[{_pct(wilson[0])}, {_pct(wilson[1])}]" if wilson else "–"
        fr = cell.get("fr")
        colour = heatmaps.cmap_hex(heatmaps.FR_CMAP, fr) if cell.get("n") and fr is not None else ""
        swatch = f'<span class="swatch" style="background:{colour}"></span>' if colour else ""
        region = cell.get("region")
        rows.append(
            f'<tr class="{"sel" if cell.get("selected") else ""}"><td class="l">'
            f"r{cell['row']}c{cell['col']}</td>"
            f'<td class="l">{_e(_bounds(cell["bounds"])) if cell.get("bounds") else "–"}</td>'
            f"<td>{_num(cell.get('n'))}</td><td>{_num(cell.get('failures'))}</td>"
            f"<td>{swatch}{_pct(fr)}</td><td>{interval}</td><td>{_num(cell.get('llr'), 2)}</td>"
            f"<td>{_num(cell.get('n_errors', 0))}</td>"
            f"<td>{'R' + _e(region) if region is not None else ''}</td>"
            f"<td>{'' if cell.get('feasible', True) else 'no'}</td></tr>"
        )
    return (
        '<table id="cells"><thead><tr><th class="l">cell</th><th class="l">world bounds</th>'
        "<th>n</th><th>failures</th><th>FR</th><th>Wilson 95%</th><th>LLR</th><th>errors</th>"
        "<th>region</th><th>infeasible</th></tr></thead><tbody>"
        + "".join(rows)
        + "</tbody></table>"
    )


def _cell_name(cell: tuple[int, int] | None) -> str:
    return f"r{cell[0]}c{cell[1]}" if cell is not None else "–"


def _errors_section(report: ReportJson, rollouts: Sequence[RolloutRecord] | None) -> str:
    total = int(report.get("n_errors") or 0)
    if rollouts is not None:
        errors = [r for r in rollouts if r.is_error and r.extra.get("arm") != "control"]
        total = max(total, len(errors))
    else:
        errors = []
    control = report.get("control")
    # the control arm's error lines, as control_summary built them from the rollout records
    control_errors: Sequence[Mapping[str, Any]] = (
        (control.get("errors") or []) if isinstance(control, Mapping) else []
    )
    n_control = int(control.get("n_errors") or 0) if isinstance(control, Mapping) else 0
    if total == 0 and n_control == 0:
        return (
            '<p class="muted" id="errors">No error outcomes (every rollout ran to a verdict).</p>'
        )
    parts = [
        f'<p id="errors">{total} rollout(s) ended in an <b>error</b> (policy or simulator '
        "exception, rejected placement): they are not failures and are left out of every "
        "statistic.</p>"
    ]
    if errors:
        parts.append(_error_tables(errors))
    elif total:
        by_cell = [
            f"r{c['row']}c{c['col']}: {c['n_errors']}" for c in report["cells"] if c.get("n_errors")
        ]
        parts.append(f'<p class="muted">per cell: {_e(", ".join(by_cell))}</p>')
    if n_control:
        parts.append(
            f'<p id="control-errors">{n_control} rollout(s) of the <b>control arm</b> '
            "(distractor removed) ended in an error; they count toward the error limit.</p>"
        )
        listed = [
            RolloutRecord(
                float(e["x"]),
                float(e["y"]),
                False,
                e.get("seed"),
                tuple(e["cell"]),
                e.get("k"),
                str(e["error"]),
            )
            for e in control_errors
            if isinstance(e, Mapping)
        ]
        if listed:
            parts.append(_error_tables(listed, "control-arm "))
    return "".join(parts)


def _error_tables(errors: Sequence[RolloutRecord], kind: str = "") -> str:
    """The error messages counted, and every error rollout (the first 200) in a fold."""
    by_message = Counter((r.error or "").splitlines()[0][:200] for r in errors)
    counts = (
        '<table><thead><tr><th class="l">error</th><th>count</th></tr></thead><tbody>'
        + "".join(
            f'<tr><td class="l">{_e(m)}</td><td>{c}</td></tr>' for m, c in by_message.most_common()
        )
        + "</tbody></table>"
    )
    rows = "".join(
        f'<tr><td class="l">{_cell_name(r.cell)}</td><td>{r.x:.4f}</td>'
        f'<td>{r.y:.4f}</td><td>{_num(r.seed)}</td><td class="l">{_e(r.error)}</td></tr>'
        for r in errors[:200]
    )
    return (
        f"{counts}<details><summary>all {len(errors)} {kind}error rollouts</summary><table>"
        '<thead><tr><th class="l">cell</th><th>x</th><th>y</th><th>seed</th>'
        f'<th class="l">error</th></tr></thead><tbody>{rows}</tbody></table></details>'
    )


def package_versions() -> dict[str, str]:
    """Installed versions of :data:`VERSIONED` (and Python), from package metadata only."""
    versions = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return versions


def _reproduce(report: ReportJson, log_name: str | None) -> str:
    settings = report.get("settings") or {}
    lines = []
    command = report.get("reproduce")
    if command:
        lines.append(f"# re-run the test\n{command}")
    if log_name:
        lines.append(
            f"# re-analyse the rollout log (no rollouts re-run)\npytest-pbs analyze {log_name}"
        )
        lines.append(f"# re-render this page\npytest-pbs report {log_name} --html OUT.html")
    parts = [f"<p>Run seed <b>{_e(report.get('seed'))}</b>"]
    if report.get("test"):
        parts.append(f" · test <code>{_e(report['test'])}</code>")
    if report.get("source"):
        parts.append(f" · source <code>{_e(report['source'])}</code>")
    parts.append("</p>")
    if lines:
        parts.append("<pre>" + _e("\n\n".join(lines)) + "</pre>")
    if settings:
        parts.append(
            "<p>Settings: <code>"
            + _e(", ".join(f"{k}={v}" for k, v in settings.items()))
            + "</code></p>"
        )
    versions = package_versions()
    parts.append(
        "<p>Packages: <code>"
        + _e(", ".join(f"{k} {v}" for k, v in versions.items()))
        + "</code></p>"
    )
    return "".join(parts)


def _meta(
    report: Mapping[str, object], title_meta: Mapping[str, object] | None
) -> dict[str, object]:
    meta: dict[str, object] = {
        k: report.get(k) for k in ("policy", "scene", "seed", "grid", "test")
    }
    meta.update({k: v for k, v in (title_meta or {}).items() if v is not None})
    return meta


def render_html_report(
    report: ReportJson,
    *,
    rollouts: Sequence[RolloutRecord] | None = None,
    scene: Scene | TopView | None = None,
    title_meta: Mapping[str, object] | None = None,
    log_name: str | None = None,
    top_view_size: int = 512,
    side_panel: str | None = None,
) -> str:
    """The HTML report of one pbs test, as a string (see :func:`write_html_report`)."""
    meta = _meta(report, title_meta)
    where, fr_map, llr_map = _figures(report, rollouts, scene, meta, top_view_size)
    word, css, reasons_html = _verdict_parts(report)
    name = meta.get("test") or report.get("source") or "pbs report"
    sub = heatmaps.title_line(report, meta)
    if report.get("instruction"):
        sub += f" · task “{report['instruction']}”"
    generated = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    hero = f"""<section class="hero" id="verdict-section">
 <div class="text">
  <div class="verdict {css}" id="verdict"><div class="word">{_e(word)}</div>
   <ul>{reasons_html}</ul></div>
  <div class="headline" id="headline">{_headline(report)}</div>
  {_notes_html(report, rollouts)}
  <h2>Summary</h2>{_cards(report)}
  <h2>Regions</h2>{_regions_table(report)}
  {_leaf_regions_table(report)}
 </div>
 <div class="where">{figure_html(where, report)}</div>
</section>"""
    body = f"""
<main>
<h1>{_e(name)}</h1>
<p class="sub">{_e(sub)} · generated {generated}</p>
{hero}
<h2>Heatmaps</h2>
<p class="muted">Failure rate on a fixed 0–100% scale ({_fr_ticks()}); LLR from 0 to the
largest cell LLR or the scan's critical LLR. Selected regions are outlined in
<span class="swatch" style="background:{heatmaps.REGION_COLOR}"></span>cyan everywhere.
Hover a cell for its counts and Wilson 95% interval.</p>
<div class="figs" id="heatmaps">{figure_html(fr_map, report)}{side_panel or ""}
{figure_html(llr_map, report)}</div>
<h2>Cells</h2>
<p class="muted">Sorted by LLR, then failure rate; selected cells in bold.</p>
{_cells_table(report)}
<h2>Errors</h2>{_errors_section(report, rollouts)}
<h2>Reproduce</h2>{_reproduce(report, log_name)}
</main>"""
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{word} · {_e(name)} · pytest-pbs</title><style>{_CSS}</style></head>"
        f"<body>{body}<script>{_SCRIPT}</script></body></html>\n"
    )


def _figures(
    report: ReportJson,
    rollouts: Sequence[RolloutRecord] | None,
    scene: Scene | TopView | None,
    meta: Mapping[str, object],
    top_view_size: int,
) -> tuple[heatmaps.Figure, heatmaps.Figure, heatmaps.Figure]:
    """The page's three figures: the table from above, the failure-rate and the LLR map."""
    top_view = extent = None
    if scene is not None:
        top_view, extent = heatmaps.scene_top_view(scene, top_view_size)
    where = heatmaps.top_view_figure(
        report, rollouts, top_view=top_view, extent=extent, title_meta=meta
    )
    return where, heatmaps.failure_rate_heatmap(report, meta), heatmaps.llr_heatmap(report, meta)


def _verdict_parts(report: Mapping[str, object]) -> tuple[str, str, str]:
    """``(word, css class, reasons as <li> items)`` of the verdict box."""
    verdict = report.get("verdict")
    if isinstance(verdict, Mapping):
        passed = bool(verdict.get("passed"))
        reasons = list(verdict.get("reasons") or [])
    else:
        passed = not report.get("regions")
        reasons = ["no gate was applied (a report from pytest-pbs analyze); shown: regions found"]
    word, css, caveat = _verdict_word(report, passed)
    if caveat:
        reasons = [caveat, *reasons]
    reasons_html = "".join(f"<li>{_e(r)}</li>" for r in reasons) or (
        "<li>no threshold exceeded</li>"
    )
    return word, css, reasons_html


def _notes_html(report: ReportJson, rollouts: Sequence[RolloutRecord] | None) -> str:
    """The muted notes under the headline: missing cells, the analysis note, early stop."""
    missing = report.get("missing_cells") or []
    notes = []
    if missing:
        notes.append(
            f"{len(missing)} cell(s) did not report: " + " ".join(f"r{r}c{c}" for r, c in missing)
        )
    if report.get("note"):
        notes.append(str(report["note"]))
    if isinstance(report.get("early_stop"), Mapping):
        from pytest_pbs.report.terminal import early_stop_line

        notes.append(early_stop_line(report["early_stop"]))
    if rollouts is None:
        notes.append("rollout positions not available (no rollout log next to the report)")
    return "".join(f'<p class="muted">{_e(n)}</p>' for n in notes)


def _fr_ticks() -> str:
    """Swatches of the failure-rate scale at 0, 25, 50, 75 and 100 %."""
    return " ".join(
        f'<span class="swatch" style="background:{heatmaps.cmap_hex(heatmaps.FR_CMAP, v)}"></span>'
        f"{int(100 * v)}%"
        for v in (0.0, 0.25, 0.5, 0.75, 1.0)
    )


def write_html_report(
    report: ReportJson,
    path: str | Path,
    *,
    rollouts: Sequence[RolloutRecord] | None = None,
    scene: Scene | TopView | None = None,
    title_meta: Mapping[str, object] | None = None,
    log_name: str | None = None,
    side_panel: str | None = None,
) -> Path:
    """Write the self-contained HTML report of one pbs test.

    Parameters
    ----------
    report
        The report dict (docs/method.md §6, plus ``verdict``, ``settings``, ``reproduce`` ... when
        the plugin wrote it).
    path
        Output file, conventionally ``<stem>.html``; parent directories are created.
    rollouts
        The rollout records, to plot every position by outcome and list errors.
    scene
        The scene, to draw its top view of the table under the positions (``None``: a plain
        canvas).
    title_meta
        ``policy``, ``scene``, ``seed``, ``grid``, ``test`` shown in titles, overriding the
        report's fields of the same name.
    log_name
        Name of the rollout log, shown in the reproduce commands.
    side_panel
        An HTML fragment shown beside the failure-rate map (``pytest-pbs real``'s panel).

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    PbsMissingExtraError
        If matplotlib (extra ``report``) is not installed.
    """
    text = render_html_report(
        report,
        rollouts=rollouts,
        scene=scene,
        title_meta=title_meta,
        log_name=log_name,
        side_panel=side_panel,
    )
    return atomic_write_text(Path(path), text)


def __getattr__(name: str) -> object:
    """``write_index`` moved to :mod:`pytest_pbs.report.index_page` (importing it here at the top
    would be a cycle); the old name resolves for one release."""
    if name == "write_index":
        from pytest_pbs.report.index_page import write_index

        return write_index
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
