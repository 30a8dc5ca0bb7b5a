"""docs/scenes-and-policies.md's worked example, run exactly as the page writes it.

The page's files (each ``python`` block after a ``<!-- file: NAME -->`` line) are written into
a folder outside the repository and its command is run there, in a subprocess, with and
without xdist: the map must show the blind spot the page describes.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.sim]

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "scenes-and-policies.md"
_FILE_BLOCK = re.compile(r"<!-- file: (?P<name>[\w.]+) -->\n```python\n(?P<code>.*?)\n```", re.S)


def guide_files() -> dict[str, str]:
    """File name -> source of every file block of the guide."""
    return {m["name"]: m["code"] + "\n" for m in _FILE_BLOCK.finditer(GUIDE.read_text())}


def test_the_guide_names_its_files() -> None:
    assert set(guide_files()) == {"slider_scene.py", "test_slider_pbs.py"}
    assert "pytest test_slider_pbs.py --pbs-grid=7 --pbs-k=10 -n 2" in GUIDE.read_text()


@pytest.mark.parametrize("workers", [["-n", "2"], ["-p", "no:xdist"]], ids=["n2", "no-xdist"])
def test_the_worked_example_finds_the_band_the_guide_describes(
    tmp_path: Path, workers: list[str]
) -> None:
    pytest.importorskip("mujoco")
    for name, code in guide_files().items():
        (tmp_path / name).write_text(code)
    command = [
        sys.executable,
        "-m",
        "pytest",
        "test_slider_pbs.py",
        "--pbs-grid=7",
        "--pbs-k=10",
        *workers,
        "--pbs-report=report",
        "-p",
        "no:cacheprovider",
        "-q",
    ]
    done = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    # exit 1: the gate fails on the blind spot, as the page says
    assert done.returncode == 1, done.stdout[-3000:] + done.stderr[-2000:]
    assert "significant blind spot" in done.stdout
    report = json.loads(
        (tmp_path / "report" / "test_slider_pbs__test_straight_to_goal.report.json").read_text()
    )
    assert report["n_errors"] == 0
    assert len(report["regions"]) == 1
    cells = {tuple(c) for c in report["regions"][0]["cells"]}
    # the band on the puck's straight path (y = 0 is row 3 of 7): every cell of row 3, and
    # nothing outside rows 2 to 4
    assert {(3, col) for col in range(7)} <= cells
    assert {row for row, _ in cells} <= {2, 3, 4}
    rates = {(c["row"], c["col"]): c["fr"] for c in report["cells"]}
    assert all(rates[(row, col)] == 0.0 for row in (0, 1, 5, 6) for col in range(7))
