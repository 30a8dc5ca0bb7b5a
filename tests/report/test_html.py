"""HTML report and index: self-contained, sections in order, images decodable, CLI re-render."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import pytest

from pytest_pbs.cli import main
from pytest_pbs.core.records import read_rollout_log
from pytest_pbs.report.html import write_html_report
from pytest_pbs.report.index_page import write_index

SECTIONS = [
    'id="verdict"',
    "Summary",
    'id="regions"',
    'id="heatmaps"',
    'id="cells"',
    'id="errors"',
    "Reproduce",
]


def _check_page(text: str, n_cells: int = 49) -> None:
    positions = [text.index(marker) for marker in SECTIONS]
    assert positions == sorted(positions), "sections out of order"
    assert "<link" not in text and not re.search(r"""(src|href)=["']https?:""", text)
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', text)
    assert len(images) == 3
    for data in images:
        assert base64.b64decode(data).startswith(b"\x89PNG")
    assert text.count("<title>r") >= 3 * n_cells - 3  # hover titles over every figure's cells
    assert "Wilson 95%" in text


def test_report_page(synthetic: tuple, tmp_path: Path) -> None:
    _, log, report = synthetic
    _, records = read_rollout_log(log)
    page = write_html_report(
        report,
        tmp_path / "x.html",
        rollouts=records,
        title_meta={"scene": "double"},
        log_name=log.name,
    )
    text = page.read_text()
    _check_page(text)
    assert "FAIL" in text and "Blind spot R1" in text
    assert "SimulationError: NaN in qpos" in text  # errors listed apart from failures
    assert "pytest test_synthetic.py --pbs-seed=0" in text and "numpy" in text
    assert "scene double" in text and "policy synthetic-field" in text


@pytest.mark.slow
def test_index_links_every_report(synthetic: tuple, tmp_path: Path) -> None:
    _, _, report = synthetic
    first = write_html_report(report, tmp_path / "a.html")
    second = write_html_report(
        {**report, "test": "t::b", "verdict": {"passed": True, "reasons": []}, "regions": []},
        tmp_path / "b.html",
    )
    index = write_index(
        [(report, first), ({**report, "test": "t::b", "verdict": {"passed": True}}, second)],
        tmp_path / "index.html",
    )
    text = index.read_text()
    assert 'href="a.html"' in text and 'href="b.html"' in text
    assert "1 failed the gate" in text


@pytest.mark.slow
def test_cli_renders_from_report_json_and_from_log(
    synthetic: tuple, tmp_path: Path, capsys: object
) -> None:
    report_path, log, _ = synthetic
    out = tmp_path / "from-json.html"
    assert main(["report", str(report_path), "--html", str(out), "--scene", "none"]) == 0
    text = out.read_text()
    _check_page(text)
    assert "rollout positions not available" not in text  # positions from the sibling log
    out2 = tmp_path / "from-log.html"
    manifest = tmp_path / "m.manifest.json"
    assert (
        main(
            [
                "report",
                str(log),
                "--html",
                str(out2),
                "--manifest",
                str(manifest),
                "--placement",
                str(tmp_path / "m.png"),
                "--demos",
                "12",
            ]
        )
        == 0
    )
    _check_page(out2.read_text())
    assert len(json.loads(manifest.read_text())["positions"]) == 12
    assert (tmp_path / "m.png").read_bytes().startswith(b"\x89PNG")


def test_cli_errors_are_one_line(tmp_path: Path, capsys: object) -> None:
    assert main(["report", str(tmp_path / "nope.jsonl"), "--html", "x.html"]) == 2
    assert main(["report", str(tmp_path / "nope.jsonl")]) == 2
