"""Files a report, stored run or factors JSON names stay in its own folder.

A report from a shared folder could name any file (``top_view.file`` absolute, with ``..``, or
a planted symlink): ``pytest-pbs report --html`` would embed that image into the page. Every
reader refuses such a name, naming the file and the field.
"""

from __future__ import annotations

import base64
import io
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pytest_pbs.cli import main
from pytest_pbs.core.confined import confined_file, named_file_problem
from pytest_pbs.core.files import read_json_document, validate_document
from pytest_pbs.errors import PbsInputError
from pytest_pbs.report.factors import render_factors_html
from pytest_pbs.report.json_report import read_report, write_report


def _png(colour: tuple[int, int, int]) -> bytes:
    import matplotlib.image

    image = np.zeros((8, 8, 3), dtype=np.uint8)
    image[...] = colour
    buffer = io.BytesIO()
    matplotlib.image.imsave(buffer, image, format="png")
    return buffer.getvalue()


def _copy_run(synthetic: tuple[Path, Path, Any], folder: Path) -> tuple[Path, dict[str, Any]]:
    """The shared synthetic run's report and rollout log copied into ``folder``."""
    report_path, log_path, report = synthetic
    shutil.copy(log_path, folder / log_path.name)
    shutil.copy(report_path, folder / report_path.name)
    return folder / report_path.name, dict(report)


@pytest.fixture
def folders(tmp_path: Path, synthetic: tuple[Path, Path, Any]) -> tuple[Path, Path, Path]:
    """``(report folder, its report JSON, a secret PNG outside the folder)``."""
    outside = tmp_path / "private"
    outside.mkdir()
    secret = outside / "secret.png"
    secret.write_bytes(_png((250, 3, 7)))
    folder = tmp_path / "shared"
    folder.mkdir()
    report_path, _ = _copy_run(synthetic, folder)
    return folder, report_path, secret


def _name_top_view(report_path: Path, name: str) -> dict[str, Any]:
    report = json.loads(report_path.read_text())
    report["top_view"] = {"file": name, "extent": [-0.4, 0.4, -0.3, 0.3]}
    report_path.write_text(json.dumps(report))
    return report


def _report_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    try:
        code = main(["report", *argv])
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out + err


def _embedded_images(page: str) -> list[bytes]:
    marker = 'src="data:image/png;base64,'
    return [base64.b64decode(part.split('"', 1)[0]) for part in page.split(marker)[1:] if part]


@pytest.mark.parametrize("how", ["absolute", "dot-dot"])
def test_report_html_refuses_a_top_view_outside_the_folder(
    folders: tuple[Path, Path, Path],
    how: str,
    capsys: pytest.CaptureFixture[str],
    schema_exempt: Any,
) -> None:
    folder, report_path, secret = folders
    name = str(secret) if how == "absolute" else "../private/secret.png"
    _name_top_view(schema_exempt(report_path), name)
    out = folder / "page.html"
    code, text = _report_cli(capsys, str(report_path), "--html", str(out))
    assert code == 2, text
    assert "field top_view.file" in text and repr(name) in text and str(report_path) in text
    assert not out.exists()


def test_report_html_refuses_a_top_view_link_that_leaves_the_folder(
    folders: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """A planted ``<stem>.topview.png`` symlink: the name is plain, its target is not inside."""
    folder, report_path, secret = folders
    (folder / "synthetic.topview.png").symlink_to(secret)
    _name_top_view(report_path, "synthetic.topview.png")
    out = folder / "page.html"
    code, text = _report_cli(capsys, str(report_path), "--html", str(out))
    assert code == 2, text
    assert "field top_view.file" in text and "link that leads out of the folder" in text
    assert not out.exists()


def test_a_top_view_inside_the_folder_is_embedded_even_through_a_link_inside(
    folders: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """What stays inside the folder still works: a plain name, and a link to a file beside it."""
    folder, report_path, _ = folders
    view = _png((10, 200, 30))
    (folder / "views").mkdir()
    (folder / "views" / "real.png").write_bytes(view)
    (folder / "synthetic.topview.png").symlink_to(Path("views") / "real.png")
    _name_top_view(report_path, "synthetic.topview.png")
    out = folder / "page.html"
    code, text = _report_cli(capsys, str(report_path), "--html", str(out))
    assert code == 0, text
    assert out.is_file()
    assert len(_embedded_images(out.read_text())) == 3  # the top view figure and two heatmaps


def test_report_refuses_a_sibling_log_link_that_leaves_the_folder(
    folders: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    folder, report_path, _ = folders
    log = folder / "synthetic.rollouts.jsonl"
    moved = folder.parent / "private" / "elsewhere.jsonl"
    log.rename(moved)
    log.symlink_to(moved)
    code, text = _report_cli(capsys, str(report_path), "--html", str(folder / "page.html"))
    assert code == 2, text
    assert "sibling rollout log" in text and "leads out of the folder" in text


@pytest.mark.parametrize(
    ("name", "problem"),
    [
        ("/etc/passwd", "absolute path"),
        ("..", "'..'"),
        ("../x.png", "'..'"),
        ("a/../../x.png", "'..'"),
        ("a\\..\\x.png", "'..'"),
        ("\\\\server\\share\\x.png", "absolute path"),
        ("C:x.png", "drive or a URL"),
        ("file:///etc/x.png", "drive or a URL"),
        ("javascript:alert(1)", "drive or a URL"),
        ("x\x00.png", "NUL"),
        ("", "not a file name"),
        (5, "not a file name"),
    ],
)
def test_named_file_problem_refuses_names_that_leave_the_folder(name: object, problem: str) -> None:
    found = named_file_problem(name)
    assert found is not None and problem in found


@pytest.mark.parametrize("name", ["a.png", "sub/a.png", "..a.png", "a..b.png", "a b.png"])
def test_named_file_problem_accepts_names_inside(name: str, tmp_path: Path) -> None:
    assert named_file_problem(name) is None
    assert confined_file(tmp_path, name, where="w", field="f").is_relative_to(tmp_path.resolve())


def test_read_report_refuses_a_name_outside_and_names_the_field(
    folders: tuple[Path, Path, Path], schema_exempt: Any
) -> None:
    """Read anywhere (report, compare, --pbs-baseline): refused before the schema is checked."""
    _, report_path, secret = folders
    _name_top_view(schema_exempt(report_path), str(secret))
    with pytest.raises(PbsInputError, match=r"field top_view\.file: .* is an absolute path"):
        read_report(report_path)


def test_the_schema_itself_refuses_a_name_outside(folders: tuple[Path, Path, Path]) -> None:
    """The pattern in ``report.schema.json`` says the same to any other JSON Schema reader."""
    import jsonschema

    from pytest_pbs.core.files import schema

    _, report_path, _ = folders
    report = json.loads(report_path.read_text())
    validator = jsonschema.Draft202012Validator(schema("report"))
    for name, valid in (("../x.png", False), ("/x.png", False), ("x.topview.png", True)):
        report["top_view"] = {"file": name, "extent": [0, 1, 0, 1]}
        assert validator.is_valid(report) is valid, name


def test_a_stored_run_refuses_a_name_outside(
    folders: tuple[Path, Path, Path], tmp_path: Path, schema_exempt: Any
) -> None:
    _, report_path, _ = folders
    report = json.loads(report_path.read_text())
    report["top_view"] = {"file": "../../x.png", "extent": [0, 1, 0, 1]}
    entry = schema_exempt(tmp_path / "0001_abc.json")
    entry.write_text(json.dumps({"id": "0001", "tests": {"t.py::t": report}}))
    with pytest.raises(PbsInputError, match=r"field tests\['t.py::t'\]\.top_view\.file"):
        read_json_document(entry, "stored-run")


def _factors_doc(html_name: str) -> dict[str, Any]:
    return {
        "version": 1,
        "test": "t.py::t",
        "alpha": 0.05,
        "depends_on": [],
        "interacts_with_position": [],
        "effects": [],
        "maps": [],
        "combinations": [
            {
                "levels": {"d": "a"},
                "key": "t.py::t[d=a]",
                "n_rollouts": 1,
                "fr": 0.0,
                "scan_p": None,
                "passed": True,
                "html": html_name,
            }
        ],
    }


@pytest.mark.parametrize("name", ["javascript:alert(1)", "../../elsewhere.html", "/x.html"])
def test_a_factors_page_links_only_files_in_its_folder(name: str) -> None:
    doc = _factors_doc(name)
    with pytest.raises(PbsInputError, match=r"field combinations\[0\]\.html"):
        validate_document(doc, "factors", "factors JSON of t.py::t")
    with pytest.raises(PbsInputError, match=r"field combinations\[0\]\.html"):
        render_factors_html(doc)
    validate_document(_factors_doc("t__t_d_a.html"), "factors", "factors JSON of t.py::t")


def test_a_top_view_that_is_no_png_is_a_clear_error(
    folders: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    folder, report_path, _ = folders
    (folder / "synthetic.topview.png").write_bytes(b"not a png")
    _name_top_view(report_path, "synthetic.topview.png")
    code, text = _report_cli(capsys, str(report_path), "--html", str(folder / "page.html"))
    assert code == 2, text
    assert "field top_view.file" in text and "not a readable PNG" in text


def test_the_written_top_view_is_read_back_from_its_own_name(
    tmp_path: Path, synthetic: tuple[Path, Path, Any]
) -> None:
    """What emit writes (a bare ``<stem>.topview.png``) passes every check: nothing regresses."""
    report_path, report = _copy_run(synthetic, tmp_path)
    (tmp_path / "synthetic.topview.png").write_bytes(_png((1, 2, 3)))
    report["top_view"] = {"file": "synthetic.topview.png", "extent": [-0.4, 0.4, -0.3, 0.3]}
    write_report(report_path, report)
    from pytest_pbs.results.emit import read_top_view

    view = read_top_view(read_report(report_path), report_path)
    assert view is not None and view.image.shape == (8, 8, 3)
    assert tuple(view.image[0, 0]) == (1, 2, 3)
