"""docs/options.md is generated from the option tables: it must match them."""

from __future__ import annotations

from pathlib import Path

from pytest_pbs.options import OPTIONS, SESSION_OPTIONS
from pytest_pbs.options.page import render_options_page

PAGE = Path(__file__).resolve().parents[2] / "docs" / "options.md"


def test_the_options_page_is_up_to_date() -> None:
    assert PAGE.read_text() == render_options_page(), (
        "docs/options.md is out of date: run "
        "`.venv/bin/python -m pytest_pbs.options.page docs/options.md`"
    )


def test_every_option_is_on_the_page() -> None:
    text = render_options_page()
    for spec in (*OPTIONS, *SESSION_OPTIONS):
        assert spec.flag in text, spec.name
