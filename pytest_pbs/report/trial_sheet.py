"""The real-trial sheet: what ``pytest-pbs trials`` writes for the person at the robot.

Four files in one folder, written atomically:

``trials.sheet.html``
    The printable sheet: how to run the trials, the placement guide picture, and one row per
    trial in run order (id, blinding code, distractor position in the scene's frame, seed);
    no cell names, which a reader of the report could map to the blind spot.
``trials.placement.png``
    The placement guide alone: the table from above with every trial's numbered position.
``trials.csv``
    To fill in: ``trial_id,code,outcome,note``; outcome 1 = the task failed, 0 = it
    succeeded, empty = not run yet.
``trials.plan.json``
    The plan (strata and simulated partner outcomes, kept off the sheet and the CSV so that
    whoever runs and scores the trials is blind to them); ``pytest-pbs real`` reads it.
"""

from __future__ import annotations

import base64
import csv
import html
import io
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path

from pytest_pbs.core.files import (
    atomic_write_bytes,
    atomic_write_text,
    validate_document,
    write_json_document,
)
from pytest_pbs.core.real_trials import CSV_COLUMNS, TrialPlan
from pytest_pbs.core.topview import TopView
from pytest_pbs.report import heatmaps

__all__ = ["SHEET_FILES", "csv_template", "placement_png", "sheet_html", "write_trial_sheet"]

#: File names inside the output folder, by role.
SHEET_FILES = {
    "sheet": "trials.sheet.html",
    "placement": "trials.placement.png",
    "csv": "trials.csv",
    "plan": "trials.plan.json",
}

_CSS = """
body { font: 12px/1.4 system-ui, sans-serif; color: #1f2328; margin: 18px; }
h1 { font-size: 18px; margin: 0 0 4px; } .sub { color: #59636e; margin: 0 0 10px; }
ol.how { margin: 6px 0 12px 18px; padding: 0; }
img { max-width: 100%; border: 1px solid #d1d9e0; }
table { border-collapse: collapse; margin-top: 10px; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #8c959f; padding: 3px 8px; text-align: right; }
th { background: #eef1f4; } td.l, th.l { text-align: left; } td.box { width: 70px; }
td.note { width: 220px; }
@media print { body { margin: 8mm; } tr { page-break-inside: avoid; } }
"""


def csv_template(plan: TrialPlan) -> str:
    """The CSV to fill in: one row per trial, outcome and note empty."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for trial in plan.trials:
        writer.writerow([trial.id, trial.code, "", ""])
    return out.getvalue()


def placement_png(plan: TrialPlan, top_view: TopView | None) -> bytes:
    """The placement guide: the whole workspace from above, each trial's number at its spot.

    No region is drawn and markers do not differ by stratum: the sheet stays blind.
    """
    heatmaps.matplotlib_module()
    from matplotlib import patheffects

    report_like: dict[str, object] = {
        "grid": plan.meta["grid"],
        "workspace": plan.meta["workspace"],
    }
    fig = heatmaps.new_figure(8.0, 8.6)
    ax = fig.add_axes((0.09, 0.07, 0.88, 0.84))
    image = extent = None
    if top_view is not None:
        image, extent = top_view.image, top_view.extent
    heatmaps.draw_top_view(ax, report_like, image, extent)
    xs = [t.x for t in plan.trials]
    ys = [t.y for t in plan.trials]
    ax.scatter(xs, ys, s=30, c="#ffdd00", edgecolors="black", zorder=7)
    halo = [patheffects.withStroke(linewidth=2.5, foreground="white")]
    for number, trial in enumerate(plan.trials, start=1):
        ax.annotate(
            str(number),
            (trial.x, trial.y),
            xytext=(4, 4),
            textcoords="offset points",
            fontsize=8,
            fontweight="bold",
            zorder=8,
            path_effects=halo,
        )
    fig.suptitle("Real trials: distractor positions", fontsize=13, fontweight="bold", y=0.975)
    ax.set_title(
        "place the distractor's centre on the numbered dot (trial T<number>); scene frame, metres",
        fontsize=8.5,
        color="#333333",
    )
    out = io.BytesIO()
    fig.savefig(out, format="png", dpi=heatmaps.DPI * 1.5)
    return out.getvalue()


def _rows(plan: TrialPlan) -> str:
    rows = []
    for number, trial in enumerate(plan.trials, start=1):
        rows.append(
            f"<tr><td>{number}</td><td class='l'>{trial.id}</td><td class='l'><b>{trial.code}"
            f"</b></td><td>{trial.x:+.4f}</td><td>{trial.y:+.4f}</td><td>{trial.seed}</td>"
            "<td class='box'></td><td class='note'></td></tr>"
        )
    return "".join(rows)


def sheet_html(plan: TrialPlan, png: bytes) -> str:
    """The printable sheet as one self-contained HTML page."""
    meta: Mapping[str, object] = plan.meta
    e = html.escape
    policy = meta.get("policy")
    if policy and ("/" in str(policy) or "\\" in str(policy)):
        policy = Path(str(policy)).name  # a checkpoint folder: its name, not a machine path
    parts = (meta.get("scene"), policy, meta.get("source"), f"plan seed {meta['seed']}")
    who = " · ".join(str(v) for v in parts if v)
    generated = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    task = e(str(meta.get("instruction") or "the task"))
    picture = base64.b64encode(png).decode("ascii")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Real trials · pytest-pbs</title>
<style>{_CSS}</style></head><body>
<h1>Real trials: {len(plan.trials)} runs of “{task}”</h1>
<p class="sub">{e(who)} · generated {generated}</p>
<ol class="how">
<li>Run the trials in the order below, one episode each, with the policy under test.</li>
<li>Before each, set the scene as for any episode, then put the distractor's centre at
 (x, y) in the scene's frame (metres; the picture shows where). The seed is the simulated
 partner's: on a simulator stand-in it sets the rest of the scene exactly.</li>
<li>Score each episode as in simulation: 1 = the task failed, 0 = it succeeded. Whoever
 scores sees only the code. Write it in <code>trials.csv</code> (trial_id, code, outcome,
 note); leave the outcome empty for a trial not run yet.</li>
<li>Then: <code>pytest-pbs real REPORT trials.csv</code>.</li>
</ol>
<img alt="placement guide" src="data:image/png;base64,{picture}">
<table><thead><tr><th>#</th><th class="l">trial</th><th class="l">code</th><th>x (m)</th>
<th>y (m)</th><th>seed</th><th>outcome</th><th class="l">note</th></tr></thead>
<tbody>{_rows(plan)}</tbody></table>
</body></html>
"""


def write_trial_sheet(
    plan: TrialPlan, folder: str | Path, top_view: TopView | None = None
) -> list[Path]:
    """Write the sheet, the placement PNG, the CSV and the plan into ``folder``.

    Raises
    ------
    PbsInputError
        If the plan breaks its schema (a bug, not bad input).
    PbsMissingExtraError
        If matplotlib (extra ``report``) is not installed.
    """
    out = Path(folder)
    document = plan.to_json()
    validate_document(document, "trial-plan", str(out / SHEET_FILES["plan"]))
    png = placement_png(plan, top_view)
    return [
        atomic_write_text(out / SHEET_FILES["sheet"], sheet_html(plan, png)),
        atomic_write_bytes(out / SHEET_FILES["placement"], png),
        atomic_write_text(out / SHEET_FILES["csv"], csv_template(plan)),
        write_json_document(out / SHEET_FILES["plan"], document),
    ]
