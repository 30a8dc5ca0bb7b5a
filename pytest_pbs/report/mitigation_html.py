"""The before/after page of a mitigation round: both failure-rate heatmaps side by side."""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.files import atomic_write_text
from pytest_pbs.report.heatmaps import failure_rate_heatmap


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}%"


def _num(value: float | None, spec: str = ".2f") -> str:
    return "n/a" if value is None else format(value, spec)


def write_mitigation_html(
    summary: Mapping[str, Any],
    before_report: ReportJson,
    after_report: ReportJson,
    path: str | Path,
) -> Path:
    """Write a self-contained HTML page comparing the runs before and after fine-tuning."""
    images = []
    for label, report in (("before", before_report), ("after", after_report)):
        figure = failure_rate_heatmap(report, {"policy": label})
        data = base64.b64encode(figure.png).decode("ascii")
        images.append(
            f'<figure><img alt="{html.escape(figure.alt)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{label}</figcaption></figure>"
        )
    b, a, change = summary["before"], summary["after"], summary["change"]
    rows = [
        ("failure rate FR", _pct(b["fr"]), _pct(a["fr"]), _pct(change["fr"])),
        (
            "FR inside the mitigated region",
            _pct(b["fr_in_region"]),
            _pct(a["fr_in_region"]),
            _pct(change["fr_in_region"]),
        ),
        (
            "FR outside it",
            _pct(b["fr_out_region"]),
            _pct(a["fr_out_region"]),
            "n/a"
            if change["fr_out_region_abs"] is None
            else f"{100 * change['fr_out_region_abs']:+.1f} points",
        ),
        ("region LLR", _num(b["region_llr"]), _num(a["region_llr"]), _pct(change["region_llr"])),
        ("Moran's I", _num(b["morans_i"], ".3f"), _num(a["morans_i"], ".3f"), ""),
        ("scan p", _num(b["scan_p"], ".4g"), _num(a["scan_p"], ".4g"), ""),
        ("rollouts", str(b["n_rollouts"]), str(a["n_rollouts"]), ""),
    ]
    table = "".join(
        f"<tr><th>{html.escape(name)}</th><td>{x}</td><td>{y}</td><td>{z}</td></tr>"
        for name, x, y, z in rows
    )
    cells = " ".join(f"r{r}c{c}" for r, c in summary["region"]) or "none"
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>PBS mitigation</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
th, td {{ border: 1px solid #ccc; padding: 0.3em 0.8em; text-align: right; }}
th:first-child {{ text-align: left; }}
.figs {{ display: flex; gap: 1em; flex-wrap: wrap; }}
figure {{ margin: 0; }} img {{ max-width: 560px; }}
</style></head><body>
<h1>Mitigation: before and after LoRA fine-tuning</h1>
<p>Mitigated region: {html.escape(cells)}; {summary["n_demos"]} demonstrations;
adapter <code>{html.escape(str(summary["adapter"]))}</code>. The after run uses fresh seeds.</p>
<table><tr><th></th><th>before</th><th>after</th><th>change</th></tr>{table}</table>
<div class="figs">{"".join(images)}</div>
</body></html>
"""
    return atomic_write_text(Path(path), page)
