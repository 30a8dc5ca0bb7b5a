"""Write one evaluated pbs test's files: rollout log, report JSON, HTML, manifest, placement guide.

:func:`emit` is the only place the plugin and ``pytest-pbs report`` turn an
:class:`~pytest_pbs.results.evaluation.Evaluation` into files, so both write the same set the
same way.
"""

from __future__ import annotations

import io
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pytest_pbs.core.confined import read_confined_bytes
from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.files import atomic_write_bytes, exclusive_lock, report_stem
from pytest_pbs.core.records import LogHeader, RolloutRecord, write_rollout_log
from pytest_pbs.core.topview import TopView
from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.report.json_report import write_report
from pytest_pbs.results.evaluation import Evaluation
from pytest_pbs.results.stages import stage_log_path

__all__ = ["Emitted", "VisualInputs", "emit", "read_top_view", "report_stem", "write_visuals"]


@dataclass(frozen=True)
class Emitted:
    """What :func:`emit` wrote.

    Attributes
    ----------
    files : tuple of Path
        Every file written, the report JSON first.
    warnings : tuple of str
        Problems that did not stop the writing (e.g. no matplotlib for the HTML report).
    """

    files: tuple[Path, ...]
    warnings: tuple[str, ...] = ()


def _header(result: Evaluation, **extra: object) -> LogHeader:
    settings = result.settings
    meta = {k: v for k, v in settings.to_json().items() if k not in ("workspace", "grid", "seed")}
    return LogHeader(
        settings.workspace, settings.grid, settings.seed, {"test": result.key, **extra, **meta}
    )


def emit(
    result: Evaluation,
    report_dir: Path,
    stem: str | None = None,
    *,
    visual: bool = True,
) -> Emitted:
    """Write the files of one evaluated pbs test into ``report_dir``.

    Parameters
    ----------
    result
        What :func:`pytest_pbs.results.evaluation.evaluate` returned.
    report_dir
        Output folder (created).
    stem
        File stem; default :func:`report_stem` of the test id.
    visual
        Also write the HTML report, the demo-collection manifest and the placement guide
        (needs matplotlib for the pictures).

    Returns
    -------
    Emitted
        The files written and any warnings.

    Raises
    ------
    OSError
        When the folder or a file cannot be written.
    """
    stem = stem or report_stem(result.key)
    report_dir.mkdir(parents=True, exist_ok=True)
    # two runs writing into one folder at once: each test's files are written as one set
    with exclusive_lock(report_dir / f".{stem}.lock"):
        return _emit(result, report_dir, stem, visual)


def _emit(result: Evaluation, report_dir: Path, stem: str, visual: bool) -> Emitted:
    report_path = report_dir / f"{stem}.report.json"
    log_path = report_dir / f"{stem}.rollouts.jsonl"
    report = result.report.copy()
    files: list[Path] = [report_path]
    warnings: list[str] = []
    if not result.finished:
        stage_path = stage_log_path(report_dir, stem, result.stage)
        write_rollout_log(stage_path, result.stage_records, _header(result, stage=result.stage))
        report["stage_note"] = f"{result.stage_note} (kept in {stage_path})"
        files.append(stage_path)
    write_rollout_log(log_path, [*result.records, *control_error_records(result)], _header(result))
    files.append(log_path)
    started = time.perf_counter()
    if visual and result.finished:
        try:
            _visual(result, report, report_dir, stem, log_path, files, warnings)
        except OSError:
            raise
        except Exception as exc:  # a drawing failure must not cost the report JSON
            warnings.append(
                f"pytest-pbs: the HTML report or manifest of {result.key} failed "
                f"({type(exc).__name__}: {exc}); the report JSON and rollout log are written"
            )
    report["timings"] = {
        "analysis_s": round(result.analysis_s, 3),
        "visual_reports_s": round(time.perf_counter() - started, 3),
    }
    write_report(report_path, report)
    return Emitted(tuple(files), tuple(warnings))


def control_error_records(result: Evaluation) -> list[RolloutRecord]:
    """The error outcomes of ``--pbs-control``'s control arm as rollout-log lines, tagged
    ``"arm": "control"`` (``pytest-pbs analyze`` leaves them out of the analysis)."""
    # the control arm's error lines, as control_summary built them from the rollout records
    errors: Sequence[Mapping[str, Any]] = result.control["errors"] if result.control else ()
    return [
        RolloutRecord(
            x=float(e["x"]),
            y=float(e["y"]),
            failed=False,
            seed=e.get("seed"),
            cell=(int(e["cell"][0]), int(e["cell"][1])),
            k=e.get("k"),
            error=str(e["error"]),
            extra={"arm": "control"},
        )
        for e in errors
    ]


@dataclass(frozen=True)
class VisualInputs:
    """What the HTML report, the manifest and the placement guide are drawn from.

    Attributes
    ----------
    report : dict
        The report JSON.
    records : list of RolloutRecord or None
        The rollouts, to plot every position by outcome (None: not available).
    top_view : TopView or None
        The scene's top view (None: a plain canvas).
    manifest : dict or None
        The demo-collection manifest (None: not written).
    log_name : str or None
        Name of the rollout log, shown in the reproduce commands.
    """

    report: ReportJson
    records: list[RolloutRecord] | None
    top_view: TopView | None
    manifest: dict[str, object] | None
    log_name: str | None = None


def write_visuals(
    inputs: VisualInputs,
    *,
    html: Path | None = None,
    manifest: Path | None = None,
    placement: Path | None = None,
    top_view: Path | None = None,
    title_meta: Mapping[str, object] | None = None,
) -> list[Path]:
    """Write whichever of the HTML report, manifest, placement guide and top-view PNG is asked.

    Raises
    ------
    PbsMissingExtraError
        If matplotlib (extra ``report``) is needed and missing.
    OSError
        When a file cannot be written.
    """
    from pytest_pbs.report.html import write_html_report
    from pytest_pbs.report.manifest import write_manifest, write_placement_guide

    report = inputs.report
    written: list[Path] = []
    if inputs.manifest is not None and manifest is not None:  # pure data: needs no matplotlib
        written.append(write_manifest(inputs.manifest, manifest))
    if top_view is not None and inputs.top_view is not None:
        written.append(_write_top_view_png(inputs.top_view, top_view))
    if html is not None:
        meta: dict[str, object] = {"policy": report.get("policy"), "scene": report.get("scene")}
        meta.update(title_meta or {})
        written.append(
            write_html_report(
                report,
                html,
                rollouts=inputs.records,
                scene=inputs.top_view,
                title_meta=meta,
                log_name=inputs.log_name,
            )
        )
    if inputs.manifest is not None and placement is not None:
        written.append(write_placement_guide(inputs.manifest, inputs.top_view, placement))
    return written


def _write_top_view_png(view: TopView, path: Path) -> Path:
    from pytest_pbs.report import heatmaps

    heatmaps.matplotlib_module()
    import matplotlib.image

    png = io.BytesIO()
    matplotlib.image.imsave(png, view.image, format="png")
    return atomic_write_bytes(path, png.getvalue())


def read_top_view(report: ReportJson, report_path: Path) -> TopView | None:
    """The top view :func:`emit` stored beside ``report_path`` (None when there is none).

    Raises
    ------
    PbsInputError
        If ``top_view.file`` names a file outside the report's folder (an absolute path, a
        ``..`` step, a link leading out), or the file is not an image.
    """
    entry = report.get("top_view")
    if not isinstance(entry, dict) or not entry.get("file"):
        return None
    where = str(report_path)
    data = read_confined_bytes(
        report_path.parent, entry["file"], where=where, field="top_view.file"
    )
    if data is None:
        return None
    from pytest_pbs.report import heatmaps

    heatmaps.matplotlib_module()
    import matplotlib.image
    import numpy as np

    try:
        image = matplotlib.image.imread(io.BytesIO(data), format="png")
    except Exception as exc:  # PIL and matplotlib raise several kinds on a file that is no PNG
        raise PbsInputError(
            f"{where}: field top_view.file: {entry['file']!r} is not a readable PNG image "
            f"({type(exc).__name__}: {exc}); remove the field or re-run the test"
        ) from None
    if image.dtype != np.uint8:
        image = np.clip(np.round(image * 255), 0, 255).astype(np.uint8)
    x0, x1, y0, y1 = (float(v) for v in entry["extent"])
    return TopView(image[..., :3], (x0, x1, y0, y1))


def _visual(
    result: Evaluation,
    report: ReportJson,
    report_dir: Path,
    stem: str,
    log_path: Path,
    files: list[Path],
    warnings: list[str],
) -> None:
    """Append the demo manifest JSON, then the pictures, to ``files``.

    The manifest is pure data and written in every environment; without matplotlib (the
    ``report`` extra) the pictures are left out with a warning that says so.
    """
    inputs = VisualInputs(
        report, list(result.records), result.top_view, result.manifest, log_path.name
    )
    files += write_visuals(inputs, manifest=report_dir / f"{stem}.manifest.json")
    from pytest_pbs.report import heatmaps

    try:
        heatmaps.matplotlib_module()
    except PbsMissingExtraError as exc:
        warnings.append(
            f"pytest-pbs: no HTML report, placement guide or top view for {result.key} ({exc}); "
            "the report JSON, the rollout log and the demo manifest are written"
        )
        return
    view_path = report_dir / f"{stem}.topview.png"
    if result.top_view is not None:
        files += write_visuals(inputs, top_view=view_path)
        report["top_view"] = {"file": view_path.name, "extent": list(result.top_view.extent)}
    files += write_visuals(
        inputs, html=report_dir / f"{stem}.html", placement=report_dir / f"{stem}.placement.png"
    )
