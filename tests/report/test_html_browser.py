"""The HTML report opened in headless Chromium: images decoded, tables in the DOM.

Needs Debian's chromium (``bash scripts/install_browser.sh``); skipped with the reason otherwise.
One report comes from a real plugin run (pytester), one from the tabletop scene with its top
view (marked ``sim``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from pytest_pbs.cli import main

pytestmark = pytest.mark.browser

CHROMIUM = next(
    (
        p
        for p in (
            os.environ.get("PBS_CHROMIUM"),
            "/usr/bin/chromium",
            shutil.which("chromium"),
            shutil.which("chromium-browser"),
            shutil.which("google-chrome"),
        )
        if p and Path(p).is_file()
    ),
    None,
)
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
]

HOT_SPOT_TEST = """
import numpy as np
import pytest

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), k=12)
def test_policy(pbs_cell):
    for position in pbs_cell.positions:
        rng = np.random.default_rng(position.seed)
        hot = 0.3 <= position.x <= 0.55 and 0.3 <= position.y <= 0.55
        pbs_cell.record(position, failed=bool(rng.random() < (0.7 if hot else 0.1)))
"""


def _chromium(tmp_path: Path, *args: str) -> str:
    if CHROMIUM is None:
        pytest.skip(
            "no Chromium installed: run `bash scripts/install_browser.sh` (apt-get "
            "installs Debian's chromium); none is downloaded at test time"
        )
    profile = tmp_path / "chromium-profile"
    # Chromium keeps crash-report settings in XDG_CONFIG_HOME and dconf's in XDG_CACHE_HOME
    # whatever its profile folder: both under the test's folder, not the home folder.
    env = {
        **os.environ,
        "XDG_CONFIG_HOME": str(tmp_path / "xdg-config"),
        "XDG_CACHE_HOME": str(tmp_path / "xdg-cache"),
    }
    result = subprocess.run(
        [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout


def _assert_rendered(page: Path, tmp_path: Path) -> None:
    dom = _chromium(tmp_path, "--virtual-time-budget=3000", "--dump-dom", page.as_uri())
    assert 'data-images-ok="true"' in dom, "an image did not decode in Chromium"
    assert 'data-images="3"' in dom
    assert '<table id="regions">' in dom and '<table id="cells">' in dom
    assert dom.count("<tr") > 49
    shot = tmp_path / "shot.png"
    _chromium(tmp_path, "--window-size=1400,1000", f"--screenshot={shot}", page.as_uri())
    assert shot.stat().st_size > 10_000


def test_plugin_report_renders_in_chromium(
    pytester: pytest.Pytester, tmp_path: Path, assert_dir_valid
) -> None:
    pytester.makepyfile(test_hot=HOT_SPOT_TEST)
    out = pytester.path / "rep"
    result = pytester.runpytest_subprocess(
        "-p", "no:xdist", "--pbs-permutations=199", f"--pbs-report={out}"
    )
    assert result.ret == 1, result.stdout.str()
    assert_dir_valid(out)
    (report_json,) = out.glob("*.report.json")
    page = out / "hot.html"
    assert main(["report", str(report_json), "--html", str(page), "--scene", "none"]) == 0
    assert "Blind spot R1" in page.read_text()
    _assert_rendered(page, tmp_path)


@pytest.mark.sim
def test_tabletop_report_with_top_view_renders(tmp_path: Path) -> None:
    sim = pytest.importorskip("pytest_pbs.sim")
    import numpy as np

    from pytest_pbs.core.analysis import analyze
    from pytest_pbs.core.records import RolloutRecord
    from pytest_pbs.core.seeding import cell_positions
    from pytest_pbs.core.workspace import Grid
    from pytest_pbs.report.html import write_html_report
    from pytest_pbs.report.json_report import report_dict
    from pytest_pbs.report.manifest import build_manifest, write_placement_guide

    scene = sim.load_scene("tabletop")
    try:
        grid = Grid(scene.workspace, 7)
        records = []
        for row, col in grid.cells():
            for p in cell_positions(grid, row, col, 10, 0, scene.is_feasible):
                hot = -0.2 <= p.x <= -0.08 and 0.08 <= p.y <= 0.24
                rng = np.random.default_rng(p.seed)
                failed = bool(rng.random() < (0.8 if hot else 0.1))
                records.append(RolloutRecord(p.x, p.y, failed, seed=p.seed, cell=(row, col)))
        report = report_dict(analyze(records, grid, permutations=199), meta={"scene": "tabletop"})
        assert report["regions"]
        page = write_html_report(
            report,
            tmp_path / "tabletop.html",
            rollouts=records,
            scene=scene,
            title_meta={"policy": "synthetic-field"},
        )
        manifest = build_manifest(
            report,
            scene_name=scene.name,
            instruction=scene.instruction,
            policy="synthetic-field",
            feasible=scene.is_feasible,
            n_demos=40,
            seed=0,
        )
        assert all(scene.is_feasible(p["x"], p["y"]) for p in manifest["positions"])
        guide = write_placement_guide(manifest, scene, tmp_path / "tabletop.placement.png")
        assert guide.stat().st_size > 10_000
    finally:
        scene.close()
    _assert_rendered(page, tmp_path)


@pytest.mark.sim
@pytest.mark.slow
def test_bundled_example_report_renders_in_chromium(tmp_path: Path, assert_dir_valid) -> None:
    """The plugin's own HTML of the bundled policy on the bundled scene (a small grid)."""
    pytest.importorskip("lerobot")
    import sys

    repo = Path(__file__).resolve().parents[2]
    out = tmp_path / "rep"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            str(repo / "examples" / "test_bundled_policy.py"),
            "--pbs-grid=3",
            "--pbs-k=2",
            "--pbs-permutations=99",
            f"--pbs-report={out}",
            "-p",
            "no:cacheprovider",
            "-q",
        ],
        cwd=repo,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert run.returncode in (0, 1), run.stdout[-3000:] + run.stderr[-3000:]
    (page,) = out.glob("*.html")
    dom = _chromium(tmp_path, "--virtual-time-budget=3000", "--dump-dom", page.as_uri())
    assert 'data-images-ok="true"' in dom, "an image did not decode in Chromium"
    assert 'data-images="3"' in dom
    assert '<table id="cells">' in dom
    assert "act_tabletop" in dom and "tabletop" in dom
    assert (out / page.name.replace(".html", ".manifest.json")).is_file()
    assert_dir_valid(out)
