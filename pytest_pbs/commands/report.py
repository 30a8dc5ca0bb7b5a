"""``pytest-pbs report``: re-render the HTML report (and manifest) without re-running anything."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pytest_pbs.commands import refuse_output_onto_input
from pytest_pbs.commands.analyze import add_setting_arguments, analyze_log, read_log
from pytest_pbs.core.confined import confined_file
from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.files import read_text
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.errors import PbsInputError
from pytest_pbs.report.json_report import read_report

if TYPE_CHECKING:
    from pytest_pbs.core.interfaces import Scene
    from pytest_pbs.core.topview import TopView

HELP = "re-render a report (HTML, demo manifest, placement guide) from a rollout log or report JSON"

_EPILOG = """\
INPUT is a rollout log (*.jsonl: analysed first with its header's settings, as
'pytest-pbs analyze' does; the analysis options below override them) or a report JSON
(*.report.json: rendered as it is; rollout positions come from the sibling *.rollouts.jsonl
when it exists). Negative bounds need the --workspace=XMIN,XMAX,YMIN,YMAX form.
--scene NAME draws that scene's top view (built with its default arguments) under the
positions and checks demo positions in it; by default the top view the run stored beside the
report (<stem>.topview.png) is used, or a plain canvas; 'none' draws a plain canvas.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.epilog = _EPILOG
    parser.add_argument("input", metavar="ROLLOUTS.jsonl|REPORT.json", help="what to render")
    parser.add_argument("--html", metavar="OUT.html", help="write the HTML report here")
    parser.add_argument("--manifest", metavar="OUT.json", help="write a demo-collection manifest")
    parser.add_argument(
        "--placement", metavar="OUT.png", help="write the printable placement guide"
    )
    parser.add_argument(
        "--demos", type=int, default=None, metavar="N", help="demos in the manifest (default 40)"
    )
    parser.add_argument("--scene", metavar="NAME|none", help="scene for the top view")
    parser.add_argument("--policy", metavar="CHECKPOINT", help="policy named in titles/manifest")
    add_setting_arguments(parser)


def _is_log(path: Path) -> bool:
    """Whether ``path`` is a rollout log rather than a report JSON, decided by its keys.

    A file that parses as one JSON object is a report unless it has a rollout's ``x`` or a log
    ``header`` (a one-line log); one that does not parse as a whole but whose first line is a
    JSON object is a multi-line log. The file name does not decide.
    """
    text = read_text(path, "file")
    try:
        whole = json.loads(text)
    except ValueError:
        first = next((line for line in text.splitlines() if line.strip()), "")
        try:
            return isinstance(json.loads(first), dict)
        except ValueError:
            return False  # neither: the report reader says what is wrong
    return isinstance(whole, dict) and ("x" in whole or "header" in whole)


def sibling_log(report_path: Path) -> Path | None:
    """``<stem>.rollouts.jsonl`` next to ``<stem>.report.json``, if it exists.

    Raises
    ------
    PbsInputError
        If it is a link leading out of the report's folder.
    """
    name = report_path.name
    stem = name.removesuffix(".report.json") if name.endswith(".report.json") else report_path.stem
    log = report_path.with_name(f"{stem}.rollouts.jsonl")
    if not log.is_file():
        return None
    confined_file(
        report_path.parent, log.name, where=str(report_path), field="rollout log", noun="sibling"
    )
    return log


def load_input(
    args: argparse.Namespace,
) -> tuple[ReportJson, list[RolloutRecord] | None, Path | None]:
    """``(report, rollouts or None, rollout log path or None)`` from ``args.input``."""
    path = Path(args.input)
    if not path.exists():
        raise PbsInputError(f"{path}: file not found")
    if _is_log(path):
        args.log = str(path)
        report, _, _, records = analyze_log(args)
        return report, records, path
    report = read_report(path)
    log = sibling_log(path)
    refuse_output_onto_input([("sibling rollout log", log)], _outputs(args))
    if log is None:
        return report, None, None
    _, records = read_log(log)
    return report, records, log


def _scene(name: str | None) -> Any:
    """The scene named by ``--scene`` (None for ``none`` or when not given)."""
    from pytest_pbs.sim import preload_llvm_users, resolve_scene

    if name is None or name.lower() == "none":
        return None
    constructor = resolve_scene(name, "--scene (or give none)")
    preload_llvm_users()
    return constructor()


def _outputs(args: argparse.Namespace) -> list[tuple[str, str | None]]:
    return [
        ("--html", args.html),
        ("--manifest", args.manifest),
        ("--placement", args.placement),
    ]


def _manifest(
    args: argparse.Namespace, report: ReportJson, scene: Scene | None
) -> dict[str, object]:
    """The demo-collection manifest ``--manifest`` or ``--placement`` asks for."""
    from pytest_pbs.core.defaults import DEFAULT_DEMOS
    from pytest_pbs.report.manifest import build_manifest

    if scene is None:
        print(
            "pytest-pbs report: demo positions are not checked for feasibility "
            "(pass --scene NAME to check them in that scene)",
            file=sys.stderr,
        )
    return build_manifest(
        report,
        scene_name=getattr(scene, "name", None) or report.get("scene"),
        instruction=getattr(scene, "instruction", None) or report.get("instruction"),
        policy=args.policy or report.get("policy"),
        feasible=scene.is_feasible if scene is not None else None,
        n_demos=DEFAULT_DEMOS if args.demos is None else args.demos,
    )


def _top_view(args: argparse.Namespace, report: ReportJson, scene: Scene | None) -> TopView | None:
    """The top view under the pictures: the scene's, the stored one, or None (a plain canvas)."""
    from pytest_pbs.core.topview import TopView
    from pytest_pbs.results.emit import read_top_view

    if scene is not None:
        return TopView.from_scene(scene)
    if args.scene is None and not str(args.input).endswith(".jsonl"):
        return read_top_view(report, Path(args.input))
    return None


def run(args: argparse.Namespace) -> int:
    """Render what was asked; 0 on success.

    The manifest (pure data) is written first, so that it is there even where the pictures
    cannot be drawn (no matplotlib).
    """
    from pytest_pbs.results.emit import VisualInputs, write_visuals

    if not (args.html or args.manifest or args.placement):
        raise PbsInputError("nothing to write: pass --html OUT.html, --manifest or --placement")
    refuse_output_onto_input([("ROLLOUTS.jsonl|REPORT.json", args.input)], _outputs(args))
    report, records, log = load_input(args)
    scene = _scene(args.scene)
    written: list[Path] = []
    try:
        manifest = _manifest(args, report, scene) if args.manifest or args.placement else None
        inputs = VisualInputs(report, records, None, manifest, str(log) if log else None)
        written += write_visuals(inputs, manifest=Path(args.manifest) if args.manifest else None)
        if args.html or args.placement:
            inputs = dataclasses.replace(inputs, top_view=_top_view(args, report, scene))
            written += write_visuals(
                inputs,
                html=Path(args.html) if args.html else None,
                placement=Path(args.placement) if args.placement else None,
                title_meta={"policy": args.policy} if args.policy else None,
            )
    except OSError as exc:
        raise PbsInputError(f"cannot write the output ({exc})") from None
    finally:
        if scene is not None:
            scene.close()
        for item in written:
            print(f"pytest-pbs report: wrote {item}")
    return 0
