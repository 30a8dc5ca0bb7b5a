"""The index page of a session's pbs tests (``<report dir>/index.html``): one row per test,
with its verdict, numbers and blind-spot regions, linking its HTML report."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

from pytest_pbs.core.files import atomic_write_text
from pytest_pbs.report.html_base import (
    CSS,
    SCRIPT,
    bounds_text,
    escape,
    number,
    percent,
    verdict_word,
)

__all__ = ["write_index"]


def write_index(
    entries: Iterable[tuple[Mapping[str, object], str | Path]], path: str | Path
) -> Path:
    """Write an index page linking the HTML reports of a session's pbs tests.

    Parameters
    ----------
    entries
        ``(report dict, html path)`` per pbs test; links are made relative to ``path``'s folder.
    path
        Output file, e.g. ``<report dir>/index.html``.

    Returns
    -------
    Path
        ``path``.
    """
    target = Path(path)
    rows = []
    n_fail = 0
    items = list(entries)
    for report, page in items:
        verdict = report.get("verdict")
        passed = bool(verdict.get("passed")) if isinstance(verdict, Mapping) else None
        n_fail += passed is False
        word = "–" if passed is None else verdict_word(report, passed)[0]
        colour = "var(--pass)" if passed else ("var(--fail)" if passed is False else "inherit")
        try:
            href = Path(page).resolve().relative_to(target.parent.resolve()).as_posix()
        except ValueError:
            href = Path(page).resolve().as_uri()
        listed = report.get("regions")
        regions = listed if isinstance(listed, list) else []
        where = "; ".join(f"R{r['id']} {bounds_text(r['bounds'])}" for r in regions) or "none"
        name = str(report.get("test") or Path(page).stem)
        rows.append(
            f'<tr><td class="l"><a href="{escape(href)}">{escape(name)}</a></td>'
            f'<td style="color:{colour};font-weight:700">{word}</td>'
            f"<td>{number(report.get('n_rollouts'))}</td><td>{percent(report.get('fr'))}</td>"
            f"<td>{number(report.get('region_llr'), 2)}</td><td>{number(report.get('scan_p'))}</td>"
            f'<td class="l">{escape(where)}</td></tr>'
        )
    body = (
        f'<main><h1>pytest-pbs session</h1><p class="sub">{len(items)} pbs test(s), '
        f"{n_fail} failed the gate</p>"
        '<table id="index"><thead><tr><th class="l">test</th><th>verdict</th><th>rollouts</th>'
        '<th>FR</th><th>region LLR</th><th>scan p</th><th class="l">blind-spot regions</th>'
        "</tr></thead><tbody>" + "".join(rows) + "</tbody></table></main>"
    )
    text = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>pytest-pbs session</title><style>{CSS}</style></head>"
        f"<body>{body}<script>{SCRIPT}</script></body></html>\n"
    )
    return atomic_write_text(target, text)
