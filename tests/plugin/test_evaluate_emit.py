"""``evaluate`` is pure (no pytester, no files) and ``emit`` writes what it returns; the reports
draw the scene the test used, never one rebuilt from its label."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.core.topview import TopView
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.options import PbsSettings
from pytest_pbs.results.emit import emit, read_top_view
from pytest_pbs.results.evaluation import CellPayloads, evaluate
from pytest_pbs.run.cell import PbsCell


def synthetic_failure(x: float, y: float, seed: int) -> bool:
    """Test double: a hot spot in the lower-left quarter at 0.7 over a 0.1 base."""
    p = 0.7 if (x < 0.5 and y < 0.5) else 0.1
    return bool(np.random.default_rng(seed).random() < p)


class SyntheticScene:
    """Test double of a scene: only what a report needs (name, top view, extent)."""

    name = "synthetic-scene"
    instruction = "do the synthetic task"

    def __init__(self, extent: tuple[float, float, float, float]) -> None:
        self.extent = extent
        self.resets = 0

    def reset(self, distractor_xy: object, seed: int) -> None:
        self.resets += 1

    def top_view(self, size: int = 512) -> np.ndarray:
        image = np.zeros((size, size, 3), dtype=np.uint8)
        image[: size // 2, :, 0] = 200  # a recognisable picture
        return image

    def top_view_extent(self) -> tuple[float, float, float, float]:
        return self.extent


def _payloads(
    scene: SyntheticScene | None = None, grid: int = 3, k: int = 6, policy: str = "synthetic"
) -> CellPayloads:
    settings = PbsSettings(Workspace(0.0, 1.0, 0.0, 1.0), grid=grid, k=k, seed=3, permutations=99)
    cells = {}
    for row in range(grid):
        for col in range(grid):
            cell = PbsCell(row, col, settings, "t.py::test_x")
            if scene is not None:
                cell.label(scene=scene, policy=policy)
            for position in cell.positions:
                cell.record(
                    position, failed=synthetic_failure(position.x, position.y, position.seed)
                )
            cells[(row, col)] = cell.payload(with_top_view=(row, col) == (0, 0), n_demos=8)
    return CellPayloads("t.py::test_x", cells)


def test_evaluate_is_pure_and_deterministic(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    first = evaluate(_payloads(), n_demos=8)
    second = evaluate(_payloads(), n_demos=8)
    assert list(tmp_path.iterdir()) == []  # nothing written
    assert first.report == second.report
    assert first.analysis.n_rollouts == 54
    assert first.manifest is not None and first.manifest["n_demos"] <= 8
    assert first.verdict.passed == (first.analysis.scan_p is None or first.analysis.scan_p > 0.05)


def test_missing_cells_fail_the_verdict() -> None:
    payloads = _payloads()
    partial = CellPayloads(payloads.key, {c: p for c, p in payloads.cells.items() if c != (2, 2)})
    result = evaluate(partial)
    assert result.missing_cells == ((2, 2),)
    assert not result.verdict.passed
    assert any("did not report" in r for r in result.verdict.reasons)


@pytest.mark.slow
def test_reports_draw_the_labelled_scene_object_not_a_default_one(tmp_path: Path) -> None:
    # a scene built with non-default arguments (here: its own extent): the report must show it
    scene = SyntheticScene((-0.4, 0.9, -0.3, 1.1))
    result = evaluate(_payloads(scene), n_demos=8)
    assert result.report["scene"] == "synthetic-scene"
    assert result.report["instruction"] == "do the synthetic task"
    assert result.top_view is not None and result.top_view.extent == scene.extent
    emitted = emit(result, tmp_path)
    report_path = next(p for p in emitted.files if p.name.endswith(".report.json"))
    report = json.loads(report_path.read_text())
    assert report["top_view"]["extent"] == list(scene.extent)
    view = read_top_view(report, report_path)
    assert view is not None and view.extent == scene.extent
    assert int(view.image[0, 0, 0]) == 200 and int(view.image[-1, 0, 0]) == 0
    names = {p.name for p in emitted.files}
    assert {"t__test_x.html", "t__test_x.manifest.json", "t__test_x.placement.png"} <= names


def test_manifest_uses_the_draws_checked_on_the_worker() -> None:
    # every draw in the right half is infeasible for the test: no demo may land there
    settings = PbsSettings(
        Workspace(0.0, 1.0, 0.0, 1.0),
        grid=2,
        k=4,
        seed=1,
        permutations=99,
        feasible=lambda x, y: x < 0.5,
    )
    cells = {}
    for row in range(2):
        for col in range(2):
            cell = PbsCell(row, col, settings, "t.py::test_y")
            for position in cell.positions:
                cell.record(position, failed=bool(col == 0))
            cells[(row, col)] = cell.payload(n_demos=10)
    result = evaluate(CellPayloads("t.py::test_y", cells), n_demos=10)
    assert result.manifest is not None
    assert all(p["x"] < 0.5 for p in result.manifest["positions"])


def test_top_view_round_trips_through_its_payload_encoding() -> None:
    image = np.random.default_rng(0).integers(0, 255, (16, 20, 3), dtype=np.uint8)
    view = TopView(image, (0.0, 1.0, -1.0, 1.0))
    back = TopView.from_json(json.loads(json.dumps(view.to_json())))
    assert np.array_equal(back.image, image) and back.extent == view.extent


def test_concurrent_emits_into_one_folder_leave_one_consistent_set(tmp_path: Path) -> None:
    from concurrent.futures import ThreadPoolExecutor

    def evaluation(seed: int):
        settings = PbsSettings(Workspace(0.0, 1.0, 0.0, 1.0), grid=2, k=2, seed=seed)
        cells = {}
        for row in range(2):
            for col in range(2):
                cell = PbsCell(row, col, settings, "t.py::test_x")
                for position in cell.positions:
                    cell.record(position, failed=bool(position.seed % 2))
                cells[(row, col)] = cell.payload(n_demos=4)
        return evaluate(CellPayloads("t.py::test_x", cells), n_demos=4)

    runs = [evaluation(seed) for seed in (1, 2)]
    with ThreadPoolExecutor(4) as pool:
        list(pool.map(lambda i: emit(runs[i % 2], tmp_path, visual=False), range(16)))
    report = json.loads((tmp_path / "t__test_x.report.json").read_text())
    header = json.loads((tmp_path / "t__test_x.rollouts.jsonl").read_text().splitlines()[0])[
        "header"
    ]
    assert report["settings"]["seed"] == header["seed"]
    assert not list(tmp_path.glob("*.tmp"))


def test_without_matplotlib_the_report_json_and_manifest_are_still_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A lean job (no ``report`` extra): the data files, and one note naming the extra."""
    from pytest_pbs.report.manifest import read_manifest

    result = evaluate(_payloads(SyntheticScene((0.0, 1.0, 0.0, 1.0))), n_demos=8)
    assert result.manifest is not None and result.top_view is not None
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if it were not installed
    emitted = emit(result, tmp_path)
    names = sorted(p.name for p in emitted.files)
    assert names == ["t__test_x.manifest.json", "t__test_x.report.json", "t__test_x.rollouts.jsonl"]
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == names
    assert read_manifest(tmp_path / "t__test_x.manifest.json")["n_demos"] == len(
        result.manifest["positions"]
    )
    report = json.loads((tmp_path / "t__test_x.report.json").read_text())
    assert "top_view" not in report  # it names no picture that was never drawn
    (warning,) = emitted.warnings
    assert "pip install 'pytest-pbs[report]'" in warning
    assert "the report JSON, the rollout log and the demo manifest are written" in warning


LEAN_TEST = """
import numpy as np
import pytest

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=2, k=4)
def test_x(pbs_cell):
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=bool(np.random.default_rng(p.seed).random() < 0.2))
"""


def test_a_lean_ci_job_without_matplotlib_gets_the_manifest_and_a_note(
    pytester: pytest.Pytester,
) -> None:
    """Through the plugin, matplotlib made unimportable by the job's conftest."""
    pytester.makeconftest("import sys\nsys.modules['matplotlib'] = None\n")
    pytester.makepyfile(test_lean=LEAN_TEST)
    out = pytester.path / "rep"
    result = pytester.runpytest_subprocess(
        "-p", "no:xdist", f"--pbs-report={out}", "--pbs-permutations=99"
    )
    result.assert_outcomes(passed=4)
    said = result.stdout.str() + result.stderr.str()
    assert "no HTML report, placement guide or top view for test_lean.py::test_x" in said
    assert "pip install 'pytest-pbs[report]'" in said
    written = sorted(p.name for p in out.iterdir() if p.is_file() and p.name[0] != ".")
    assert written == [
        "test_lean__test_x.manifest.json",
        "test_lean__test_x.report.json",
        "test_lean__test_x.rollouts.jsonl",
    ]


def test_a_label_with_dollars_costs_no_report_file(tmp_path: Path) -> None:
    """``$x^$`` is no math text to matplotlib here: every file is written, with no warning."""
    scene = SyntheticScene((0.0, 1.0, 0.0, 1.0))
    scene.instruction = "put the $5 cup on $x^$"
    result = evaluate(_payloads(scene, policy="ckpt $\\frac$"), n_demos=8)
    emitted = emit(result, tmp_path)
    assert emitted.warnings == ()
    names = {p.name for p in emitted.files}
    assert {"t__test_x.html", "t__test_x.manifest.json", "t__test_x.placement.png"} <= names
