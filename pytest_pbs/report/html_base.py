"""What every HTML page of pytest-pbs shares: its style sheet, its image check, how values are
written into it (escaped text, numbers, rates, world bounds) and the verdict's word."""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence

__all__ = ["CSS", "SCRIPT", "bounds_text", "escape", "number", "percent", "verdict_word"]

CSS = """
:root { --fail: #b2182b; --pass: #1a7f37; --ink: #1f2328; --muted: #59636e; --line: #d1d9e0; }
* { box-sizing: border-box; }
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: var(--ink);
  margin: 0; background: #f6f8fa; }
main { max-width: 1280px; margin: 0 auto; padding: 18px 24px 40px; }
h1 { font-size: 20px; margin: 0 0 2px; word-break: break-all; }
h2 { font-size: 16px; margin: 26px 0 8px; border-bottom: 1px solid var(--line);
  padding-bottom: 4px; }
.sub { color: var(--muted); margin: 0 0 14px; }
.hero { display: flex; gap: 22px; align-items: flex-start; flex-wrap: wrap; }
.hero .text { flex: 1 1 420px; min-width: 340px; }
.hero .where { flex: 0 1 640px; }
.verdict { border-radius: 8px; padding: 14px 18px; color: white; }
.verdict.fail { background: var(--fail); }
.verdict.pass { background: var(--pass); }
.verdict.inconclusive { background: #6b6b6b; }
.verdict .word { font-size: 26px; font-weight: 800; letter-spacing: .5px; }
.verdict ul { margin: 6px 0 0 18px; padding: 0; }
.headline { font-size: 16px; margin: 12px 0 4px; padding: 10px 14px; background: white;
  border-left: 6px solid #00b8cc; border-radius: 4px; }
.cards { display: flex; flex-wrap: wrap; gap: 8px; margin: 12px 0; }
.card { background: white; border: 1px solid var(--line); border-radius: 6px; padding: 6px 12px;
  min-width: 92px; }
.card .v { font-size: 18px; font-weight: 700; }
.card .k { color: var(--muted); font-size: 12px; }
table { border-collapse: collapse; background: white; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid var(--line); padding: 3px 8px; text-align: right; }
th { background: #eef1f4; }
td.l, th.l { text-align: left; }
tr.sel td { font-weight: 700; }
.figs { display: flex; flex-wrap: wrap; gap: 16px; }
.fig { position: relative; display: inline-block; max-width: 100%; line-height: 0; margin: 0;
  background: white; border: 1px solid var(--line); border-radius: 6px; }
.fig img { display: block; max-width: 100%; height: auto; }
.fig svg { position: absolute; left: 0; top: 0; width: 100%; height: 100%; }
.fig svg rect { fill: transparent; }
.fig svg rect:hover { fill: rgba(0, 0, 0, .12); stroke: #111; stroke-width: 1.5; }
.swatch { display: inline-block; width: 12px; height: 12px; vertical-align: -1px;
  border: 1px solid #0003; margin-right: 4px; }
.muted { color: var(--muted); }
pre { background: #0d1117; color: #e6edf3; padding: 10px 12px; border-radius: 6px; overflow-x: auto;
  line-height: 1.4; }
details > summary { cursor: pointer; color: var(--muted); }
"""

# Sets data-images-ok on <body> once every image decoded (checked by the browser test).
SCRIPT = """
window.addEventListener("load", function () {
  var imgs = Array.prototype.slice.call(document.images);
  var bad = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
  document.body.dataset.images = String(imgs.length);
  document.body.dataset.imagesOk = bad.length === 0 ? "true" : "false";
});
"""


def escape(value: object) -> str:
    """``value`` as text, HTML-escaped (quotes too)."""
    return html.escape(str(value), quote=True)


def number(value: object, digits: int = 3) -> str:
    """A number as the page shows it (``–`` for none or not finite), anything else escaped."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        return f"{value:.{digits}f}"
    return escape(value)


def percent(value: object, digits: int = 1) -> str:
    """A rate in percent (``–`` when it is not a finite number)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        return "–"
    return f"{100 * value:.{digits}f}%"


def bounds_text(bounds: Sequence[float]) -> str:
    """World bounds ``[x0, x1, y0, y1]`` as ``x [.., ..] · y [.., ..] m``."""
    x0, x1, y0, y1 = (float(v) for v in bounds)
    return f"x [{x0:.3f}, {x1:.3f}] · y [{y0:.3f}, {y1:.3f}] m"


def verdict_word(report: Mapping[str, object], passed: bool) -> tuple[str, str, str | None]:
    """``(word, css class, caveat)``: FAIL, PASS, PASS (underpowered) or INCONCLUSIVE, from the
    verdict and the report's ``power`` section (the caveat says why)."""
    if not passed:
        return "FAIL", "fail", None
    power = report.get("power")
    status = power.get("status") if isinstance(power, Mapping) else None
    reason = power.get("reason") if isinstance(power, Mapping) else None
    if status == "inconclusive":
        return "INCONCLUSIVE", "inconclusive", f"inconclusive: {reason}"
    if status == "underpowered":
        return "PASS (underpowered)", "pass", f"underpowered: {reason}"
    return "PASS", "pass", None
