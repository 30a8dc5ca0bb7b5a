"""``docs/options.md``, generated from the option tables so the page cannot drift from them.

``python -m pytest_pbs.options.page docs/options.md`` writes it; a test fails when the
committed page differs from what this module renders.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable

from pytest_pbs.options.session import SESSION_OPTIONS, SessionOptionSpec
from pytest_pbs.options.settings import MARKER_ARGS, OPTIONS, OptionSpec

__all__ = ["render_options_page"]

_HEADER = """\
# Options

Generated from the option tables (`pytest_pbs/options/`) by
`python -m pytest_pbs.options.page docs/options.md`; a test fails when this page is out of
date. `pytest --help` lists the same options under "positional blind spots".

## Per test

Each can be given as a marker argument (`@pytest.mark.pbs(grid=5)`, where the table says so),
on the command line, or as an ini key (`[tool.pytest.ini_options]` in `pyproject.toml`, or
`pytest.ini`; numbers may be TOML numbers with pytest >= 9.2). Precedence: marker argument >
command line > ini > default. A bad value is a usage error (exit code 4) before any rollout
runs, naming where it came from. `pytest-pbs analyze` takes the options marked *analyze*
without the `pbs-` prefix (`--max-window 2`).

| option | ini key | marker | analyze | default | what it does |
|---|---|---|---|---|---|
"""

_SESSION = """
## Per session

One value for the whole run (command line > ini > default).

| option | ini key | default | what it does |
|---|---|---|---|
"""

_MARKER = """
## Marker arguments that are not options

`@pytest.mark.pbs(workspace=(xmin, xmax, ymin, ymax), feasible=callable, factors={...})`:
`workspace` (metres, the scene's world frame; default the scene's own `workspace` when the
test runs `pbs_cell.run`), `feasible` (`(x, y) -> bool`: placements to avoid; default the
scene's `is_feasible`), `factors` (axes crossed with the grid, `docs/writing-tests.md`). The
marker takes, in all: ARGS.
"""


def _cell(text: object) -> str:
    text = str(text).replace("%%", "%").replace("|", "\\|")
    return text.replace("<", "&lt;").replace(">", "&gt;")


def _default(value: object) -> str:
    if value is None or value == "":
        return "none"
    if value is False:
        return "off"
    if isinstance(value, (list, tuple)) and not value:
        return "none"
    return f"`{value}`"


def _flag(spec: OptionSpec | SessionOptionSpec, metavar: str, optional: bool) -> str:
    if optional:
        return f"`{spec.flag}[={metavar}]`"
    return f"`{spec.flag}={metavar}`"


def _test_rows(specs: Iterable[OptionSpec]) -> list[str]:
    rows = []
    for spec in specs:
        flag = _flag(spec, spec.metavar, spec.const is not None)
        default = "off" if spec.const is not None and not spec.default else _default(spec.default)
        rows.append(
            f"| {flag} | `{spec.ini}` | {'yes' if spec.marker else 'no'} | "
            f"{spec.cli_flag if spec.cli else 'no'} | {default} | "
            f"{_cell(spec.help)} |"
        )
    return rows


def _session_rows(specs: Iterable[SessionOptionSpec]) -> list[str]:
    rows = []
    for spec in specs:
        if spec.kind == "flag":
            flag = f"`{spec.flag}`"
        else:
            flag = _flag(spec, spec.metavar, spec.kind == "optional")
            if spec.kind == "append":
                flag += " (repeatable)"
        ini = f"`{spec.ini_key}`" if spec.ini else "no"
        default = "off" if spec.kind == "flag" else _default(spec.default)
        rows.append(f"| {flag} | {ini} | {default} | {_cell(spec.help)} |")
    return rows


def render_options_page() -> str:
    """The Markdown of ``docs/options.md``."""
    args = ", ".join(f"`{name}`" for name in MARKER_ARGS)
    return (
        _HEADER
        + "\n".join(_test_rows(OPTIONS))
        + "\n"
        + _SESSION
        + "\n".join(_session_rows(SESSION_OPTIONS))
        + "\n"
        + _MARKER.replace("ARGS", args)
    )


if __name__ == "__main__":  # pragma: no cover - a maintenance command
    target = sys.argv[1] if len(sys.argv) > 1 else "docs/options.md"
    with open(target, "w", encoding="utf-8") as handle:
        handle.write(render_options_page())
    print(f"wrote {target}")
