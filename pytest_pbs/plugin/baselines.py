"""The baselines of ``--pbs-baseline`` / ``--pbs-compare``: read once per process, checked at
collection against each test's grid and workspace, handed to the session end."""

from __future__ import annotations

from pathlib import Path

from pytest_pbs.options import PbsSettings
from pytest_pbs.plugin.state import PbsState
from pytest_pbs.results.evaluation import Baseline

__all__ = ["check_baselines", "load_baselines"]


def load_baselines(state: PbsState) -> dict[str, Baseline]:
    """``test key -> Baseline`` (read once per process; workers read them too, to refuse at
    collection a baseline that cannot gate a test). Key ``"*"`` gates a lone test.

    Raises
    ------
    PbsInputError
        For a missing or malformed baseline, or no stored run to compare with.
    """
    if state.baselines is not None:
        return state.baselines
    from pytest_pbs.report.json_report import read_reports
    from pytest_pbs.results.store import RunStore

    options = state.config.options
    baselines: dict[str, Baseline] = {}
    if options.baseline is not None:
        for key, report in read_reports(Path(options.baseline)).items():
            baselines[key] = Baseline(report, f"{options.baseline} ({key})")
    elif options.compare is not None:
        run = RunStore(Path(options.store)).find(options.compare or None)
        for key, report in run.tests.items():
            baselines[key] = Baseline(report, f"stored run {run.id}")
    if len(baselines) == 1:
        baselines["*"] = next(iter(baselines.values()))
    state.baselines = baselines
    return baselines


def check_baselines(state: PbsState, definition: str, settings: PbsSettings) -> None:
    """Refuse at collection a baseline from another grid or workspace, or a malformed one."""
    from pytest_pbs.results.evaluation import check_baseline_fits

    baselines = load_baselines(state)
    matching = [
        b for key, b in baselines.items() if key == definition or key.startswith(definition + "[")
    ]
    if not matching and "*" in baselines:
        matching = [baselines["*"]]
    for baseline in matching:
        check_baseline_fits(baseline, settings, definition)
