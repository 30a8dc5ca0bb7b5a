"""How ``pytest-pbs real`` shows its results: a terminal table and a panel of the HTML report.

The panel sits beside the simulated failure-rate map in the report's HTML page
(:func:`pytest_pbs.report.html.render_html_report`'s ``side_panel``): the verdict, the region
and the outside rate by PPI and by the real trials alone, the contrast, and the agreement.
"""

from __future__ import annotations

import html
import math

from pytest_pbs.core.real_analysis import RealAnalysis, StratumResult
from pytest_pbs.core.stats.sim2real import Contrast, RateEstimate

__all__ = ["panel_html", "text_summary"]

_LABEL = {"region": "blind spot", "outside": "outside (control)"}


def _pct(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    return f"{100 * value:.1f}%"


def _interval(estimate: RateEstimate) -> str:
    return f"{_pct(estimate.estimate)} [{_pct(estimate.low)}, {_pct(estimate.high)}]"


def _num(value: float | None, digits: int = 2) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _contrast(contrast: Contrast) -> str:
    word = "confirmed" if contrast.confirmed else "not confirmed"
    return (
        f"{_pct(contrast.difference)} [{_pct(contrast.low)}, {_pct(contrast.high)}], "
        f"p = {_num(contrast.p_value, 3)}: {word}"
    )


def _stratum_line(result: StratumResult) -> str:
    return (
        f"  {_LABEL[result.stratum]:<18} sim {_pct(result.sim_rate):>6} ({result.sim_n} rollouts)"
        f"   real {result.failures}/{result.done} of {result.planned} planned\n"
        f"    PPI (lambda {result.ppi.lam:.2f})   {_interval(result.ppi)}\n"
        f"    real only           {_interval(result.real_only)}\n"
        f"    PPI, finite-sample  {_interval(result.ppi_finite)}"
    )


def text_summary(analysis: RealAnalysis) -> str:
    """The terminal summary of one analysis (several lines, no trailing newline)."""
    level = f"{100 * (1 - analysis.alpha):g}%"
    agreement = analysis.agreement
    lines = [
        f"real trials: {analysis.verdict.upper()} (intervals {level})",
        *(_stratum_line(analysis.strata[s]) for s in ("region", "outside")),
        f"  blind spot minus outside, PPI:       {_contrast(analysis.ppi_contrast)}",
        f"  blind spot minus outside, real only: {_contrast(analysis.real_contrast)} "
        "(Fisher's exact test)",
        f"  agreement: partner r = {_num(agreement.pair_r)} over {agreement.n_pairs} trials; "
        f"cell r = {_num(agreement.cell_r)}, MMRV = {_num(agreement.cell_mmrv, 3)} over "
        f"{len(agreement.cells)} cells",
    ]
    if analysis.pending:
        lines.append(f"  pending (no outcome yet): {len(analysis.pending)} trial(s)")
    return "\n".join(lines)


def _row(label: str, result: StratumResult) -> str:
    e = html.escape
    return (
        f"<tr><td class='l'>{e(label)}</td><td>{_pct(result.sim_rate)}</td>"
        f"<td>{result.failures}/{result.done}</td>"
        f"<td><b>{_interval(result.ppi)}</b></td><td>{_interval(result.real_only)}</td>"
        f"<td>{_interval(result.ppi_finite)}</td><td>{result.ppi.lam:.2f}</td></tr>"
    )


def panel_html(analysis: RealAnalysis) -> str:
    """The HTML panel (a ``<section>``; the report's own CSS styles it)."""
    css = "fail" if analysis.verdict == "confirmed" else "inconclusive"
    level = f"{100 * (1 - analysis.alpha):g}%"
    agreement = analysis.agreement
    pending = (
        f"<p class='muted'>{len(analysis.pending)} trial(s) without an outcome yet.</p>"
        if analysis.pending
        else ""
    )
    return f"""<section class="real" id="real-panel" style="flex:1 1 520px;min-width:380px">
<h2 style="margin-top:0">Real trials</h2>
<div class="verdict {css}" style="padding:8px 14px"><div class="word" style="font-size:20px">
blind spot {html.escape(analysis.verdict)}</div>
<ul><li>PPI: blind spot minus outside {html.escape(_contrast(analysis.ppi_contrast))}</li>
<li>real trials alone: {html.escape(_contrast(analysis.real_contrast))}</li></ul></div>
<table style="margin-top:10px"><thead><tr><th class="l">stratum</th><th>sim FR</th>
<th>real</th><th>PPI {level}</th><th>real only</th><th>PPI finite-sample</th><th>λ</th>
</tr></thead><tbody>{_row("blind spot", analysis.strata["region"])}
{_row("outside", analysis.strata["outside"])}</tbody></table>
<p class="muted">PPI: the simulated rate corrected by the paired real trials (power-tuned;
λ = 0 ignores the simulation). Agreement: simulated partner vs real outcome r =
{_num(agreement.pair_r)} over {agreement.n_pairs} trials; per cell r = {_num(agreement.cell_r)},
MMRV = {_num(agreement.cell_mmrv, 3)} over {len(agreement.cells)} cells.</p>{pending}
</section>"""
