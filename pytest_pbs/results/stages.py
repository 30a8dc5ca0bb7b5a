"""Multi-stage search strategies across pytest runs.

A strategy such as ``adaptive`` decides where stage ``s`` rolls out from the outcomes of stages
``< s``. Under pytest-xdist the items of a run are fixed before any of them runs, so each stage
is one pytest run: stage ``s`` writes ``<stem>.stage<s>.rollouts.jsonl`` into the report
directory, and the next run reads those logs (every worker reads the same files, so every
worker plans the same positions). The final stage analyses all stages together, writes the
usual ``<stem>.rollouts.jsonl`` and removes the stage logs, so the run after it starts over.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pytest_pbs.core.records import LogHeader, RolloutRecord, read_rollout_log
from pytest_pbs.core.search import get_strategy
from pytest_pbs.core.search.base import feasible_cells
from pytest_pbs.core.seeding import Position
from pytest_pbs.core.workspace import Grid
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import PbsSettings


def stage_log_path(report_dir: Path, stem: str, stage: int) -> Path:
    """Where stage ``stage`` of the test with file stem ``stem`` keeps its rollouts."""
    return report_dir / f"{stem}.stage{stage}.rollouts.jsonl"


def _matches(header: LogHeader | None, settings: PbsSettings, stage: int) -> bool:
    if header is None:
        return False
    wanted = settings.to_json()
    meta = dict(header.meta)
    return (
        header.grid == settings.grid
        and header.seed == settings.seed
        and header.workspace == settings.workspace
        and meta.get("stage") == stage
        and all(meta.get(k) == wanted[k] for k in ("k", "strategy"))
    )


def completed_stages(report_dir: Path, stem: str, settings: PbsSettings) -> list[RolloutRecord]:
    """Records of the consecutive finished stages ``0 .. s-1`` that match ``settings``.

    Stage logs from other settings (seed, grid, K, strategy, workspace) do not count, so a
    changed command line starts the search over.
    """
    n_stages = get_strategy(settings.strategy).n_stages
    records: list[RolloutRecord] = []
    for stage in range(n_stages - 1):
        path = stage_log_path(report_dir, stem, stage)
        if not path.is_file():
            break
        header, stage_records = read_rollout_log(path)
        if not _matches(header, settings, stage):
            break
        records.extend(stage_records)
    return records


@dataclass(frozen=True)
class StagePlan:
    """What this run does for one pbs test with a search strategy.

    Attributes
    ----------
    stage : int
        The stage this run executes.
    n_stages : int
        Stages of the strategy.
    positions : dict
        ``(row, col) -> positions`` of this stage (cells without rollouts are absent).
    feasible : numpy.ndarray
        Cells the scene admits a placement in.
    previous : list of RolloutRecord
        Records of the earlier stages.
    """

    stage: int
    n_stages: int
    positions: dict[tuple[int, int], list[Position]]
    feasible: np.ndarray
    previous: list[RolloutRecord]


def plan_stage(settings: PbsSettings, stem: str, report_dir: Path | None) -> StagePlan:
    """Plan the next stage of ``settings.strategy`` from the stage logs in ``report_dir``."""
    strategy = get_strategy(settings.strategy)
    if strategy.n_stages > 1 and report_dir is None:
        raise PbsInputError(
            f"strategy {settings.strategy!r} runs in {strategy.n_stages} stages, one per pytest "
            "run; give --pbs-report=DIR so the stages' rollouts are kept between runs"
        )
    grid = Grid(settings.require_workspace(), settings.grid)
    previous = completed_stages(report_dir, stem, settings) if report_dir is not None else []
    stages_done = len({r.extra.get("stage", 0) for r in previous}) if previous else 0
    budget = settings.grid * settings.grid * settings.k
    positions = strategy.allocate(
        grid, budget, stages_done, previous, settings.seed, settings.feasible
    )
    by_cell: dict[tuple[int, int], list[Position]] = {}
    for position in positions:
        by_cell.setdefault((position.row, position.col), []).append(position)
    return StagePlan(
        stage=stages_done,
        n_stages=strategy.n_stages,
        positions=by_cell,
        feasible=feasible_cells(grid, settings.seed, settings.feasible),
        previous=previous,
    )
