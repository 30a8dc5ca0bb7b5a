"""The baselines of ``--pbs-baseline`` / ``--pbs-compare``: read once per process, checked at
collection against each test's grid and workspace, handed to the session end."""

from __future__ import annotations

from pathlib import Path

from pytest_pbs.core.documents import ReportJson
from pytest_pbs.options import PbsSettings
from pytest_pbs.plugin.state import PbsState
from pytest_pbs.results.gating import Baseline

__all__ = ["check_baselines", "load_baselines"]


def _read(spec: str, store: Path) -> tuple[dict[str, ReportJson], str]:
    """``(test key -> report, name)`` of one ``--pbs-baseline``: a report file or folder, or a
    stored run id."""
    from pytest_pbs.report.json_report import read_reports
    from pytest_pbs.results.store import RunStore

    path = Path(spec)
    if path.exists():
        return read_reports(path), spec
    stored = RunStore(store).find(spec)
    return dict(stored.tests), f"stored run {stored.id}"


def load_baselines(state: PbsState) -> dict[str, Baseline]:
    """``test key -> Baseline`` (read once per process; workers read them too, to refuse at
    collection a baseline that cannot gate a test). Key ``"*"`` gates a lone test. Several
    ``--pbs-baseline`` make each test's baseline a family (one member per run that has it).

    Raises
    ------
    PbsInputError
        For a missing or malformed baseline, or no stored run to compare with.
    """
    if state.baselines is not None:
        return state.baselines
    from pytest_pbs.results.store import RunStore

    options = state.config.options
    members: dict[str, list[Baseline]] = {}
    for spec in options.baseline:
        reports, name = _read(spec, Path(options.store))
        for key, report in reports.items():
            members.setdefault(key, []).append(Baseline(report, f"{name} ({key})"))
    if options.compare is not None:
        run = RunStore(Path(options.store)).find(options.compare or None)
        for key, report in run.tests.items():
            members.setdefault(key, []).append(Baseline(report, f"stored run {run.id}"))
    baselines = {key: Baseline.of(group) for key, group in members.items()}
    if len(baselines) == 1:
        baselines["*"] = next(iter(baselines.values()))
    state.baselines = baselines
    return baselines


def check_baselines(state: PbsState, definition: str, settings: PbsSettings) -> None:
    """Refuse at collection a baseline from another grid or workspace, or a malformed one."""
    from pytest_pbs.results.gating import check_baseline_fits

    baselines = load_baselines(state)
    matching = [
        b for key, b in baselines.items() if key == definition or key.startswith(definition + "[")
    ]
    if not matching and "*" in baselines:
        matching = [baselines["*"]]
    for baseline in matching:
        check_baseline_fits(baseline, settings, definition)
