"""Security: every label, test id, instruction and error text is escaped in the HTML pages."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import pytest

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.options import PbsSettings
from pytest_pbs.results.emit import emit, report_stem
from pytest_pbs.results.evaluation import CellPayloads, evaluate
from pytest_pbs.results.session import PbsSession

pytest.importorskip("matplotlib")

EVIL = '<script>alert("pbs")</script><img src=x onerror=alert(1)>'
SETTINGS = PbsSettings(Workspace(0.0, 1.0, 0.0, 1.0), grid=2, k=3, permutations=0)


def _payloads(key: str) -> CellPayloads:
    cells = {}
    for row, col in itertools.product(range(2), range(2)):
        records = [
            RolloutRecord(
                0.25 + col / 2,
                0.25 + row / 2,
                k == 1,
                seed=k,
                cell=(row, col),
                k=k,
                error=f"RuntimeError: {EVIL}" if k == 2 and row == 0 else None,
            ).to_json()
            for k in range(3)
        ]
        cells[(row, col)] = {
            "key": key,
            "row": row,
            "col": col,
            "settings": SETTINGS.to_json(),
            "arm": "distractor",
            "stage": 0,
            "labels": {"scene": f"scene {EVIL}", "policy": f"policy {EVIL}", "instruction": EVIL},
            "feasible": True,
            "records": records,
            "top_view": None,
            "demo_draws": None,
        }
    return CellPayloads(key, cells)


def _assert_escaped(page: str) -> None:
    assert "<script>alert" not in page
    assert "<img src=x" not in page
    assert "&lt;script&gt;alert" in page
    # the page's only scripts are its own
    assert all("alert" not in s for s in re.findall(r"<script>(.*?)</script>", page, re.S))


@pytest.mark.slow
def test_report_and_index_escape_labels_test_ids_instructions_and_errors(tmp_path: Path) -> None:
    session = PbsSession()
    for name in ("one", "two"):
        key = f"test_evil.py::test_{name}[{EVIL}]"
        for payload in _payloads(key).cells.values():
            session.add(payload)
    session.max_error_rate = None
    results = session.finish(tmp_path, command=f"pytest -k '{EVIL}'")
    assert not session.warnings, session.warnings
    assert len(results) == 2
    for result in results:
        page = (tmp_path / f"{result.stem}.html").read_text()
        _assert_escaped(page)
        assert "RuntimeError: &lt;script&gt;" in page  # the error text is there, escaped
    assert session.index is not None
    _assert_escaped(session.index.read_text())


def test_emit_alone_escapes_too(tmp_path: Path) -> None:
    key = f"test_evil.py::test_policy[{EVIL}]"
    result = evaluate(_payloads(key), command=EVIL)
    emitted = emit(result, tmp_path)
    assert not emitted.warnings, emitted.warnings
    _assert_escaped((tmp_path / f"{report_stem(key)}.html").read_text())
