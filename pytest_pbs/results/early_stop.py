"""``--pbs-early-stop``: the stages of one pytest run, the controller's decisions and the board
that tells every process whether a later stage is still needed.

A test with early stop has one item per (stage, cell), stage-major (``s1_r0c0`` ...
``s1_r6c6``, ``s2_r0c0`` ...; the plugin restores that order after any reordering): stage
``j`` runs every cell's rollouts ``k_{j-1} .. k_j - 1``
(:func:`pytest_pbs.core.stats.sequential.stage_bounds`). The controller gathers each stage's
payloads (:class:`EarlyStopTracker`); once every cell of a stage has reported it runs the
group-sequential test (:func:`~pytest_pbs.core.stats.sequential.sequential_looks`) and
publishes the result on the :class:`DecisionBoard`, a folder of one small JSON file per test.
An item of stage ``j > 1`` reads the board before it runs: under xdist it waits there (bounded)
until stage ``j - 1`` is decided, so what runs does not depend on ``-n``; once the verdict is
settled the item is skipped as not needed. The statistics use the stages up to the one that
decided and nothing after it, so the verdict cannot depend on ``-n`` or timing either.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pytest_pbs.core.files import atomic_write_text
from pytest_pbs.core.stats.baseline_sequential import (
    BaselineDesign,
    StagePairs,
    baseline_looks,
    strongest_window,
)
from pytest_pbs.core.stats.sequential import (
    Look,
    SequentialDesign,
    acceptance_family,
    sequential_looks,
)
from pytest_pbs.options import PbsSettings

if TYPE_CHECKING:
    from pytest_pbs.core.documents import ReportJson
    from pytest_pbs.core.payload import CellPayload

Cell = tuple[int, int]
#: How long an xdist worker waits for the previous stage's decision before running anyway.
WAIT_SECONDS = 900.0
_POLL_SECONDS = 0.05


def design_of(settings: PbsSettings) -> SequentialDesign:
    """The group-sequential design of a test's settings (``early_stop`` stages)."""
    return SequentialDesign(
        stages=settings.early_stop,
        k=settings.k,
        alpha=settings.alpha,
        permutations=settings.permutations,
        max_window=settings.max_window,
    )


def baseline_design(settings: PbsSettings) -> BaselineDesign:
    """The early decision against a baseline of a test's settings."""
    return BaselineDesign(
        stages=settings.early_stop,
        k=settings.k,
        alpha=settings.alpha,
        permutations=settings.permutations,
        max_window=settings.max_window,
    )


class DecisionBoard:
    """One JSON file per test under ``root``: ``{"decided": j, "stopped_at": s or null}``.

    The controller writes it (atomically) after each decided stage; any process reads it.
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _path(self, key: str) -> Path:
        return self.root / (hashlib.sha1(key.encode()).hexdigest()[:20] + ".json")

    def publish(self, key: str, decided: int, stopped_at: int | None) -> None:
        """Record that stages ``1..decided`` of ``key`` are decided (and where it stopped)."""
        text = json.dumps({"decided": decided, "stopped_at": stopped_at})
        self.root.mkdir(parents=True, exist_ok=True)  # made by the first decision, not before
        atomic_write_text(self._path(key), text)

    def read(self, key: str) -> tuple[int, int | None]:
        """``(decided, stopped_at)`` of ``key`` (``(0, None)`` before any decision)."""
        try:
            data = json.loads(self._path(key).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return 0, None
        stopped = data.get("stopped_at")
        return int(data.get("decided", 0)), None if stopped is None else int(stopped)

    def wait(self, key: str, stage: int, timeout: float) -> int | None:
        """The stage that settled ``key``'s verdict, if one before ``stage`` did.

        Waits up to ``timeout`` seconds for stage ``stage - 1`` to be decided (0: no wait);
        ``None`` when it was decided without stopping, or the wait ran out.
        """
        deadline = time.monotonic() + timeout
        while True:
            decided, stopped = self.read(key)
            if stopped is not None and stopped < stage:
                return stopped
            if decided >= stage - 1 or time.monotonic() >= deadline:
                return None
            time.sleep(_POLL_SECONDS)


@dataclass
class EarlyStopTracker:
    """The controller's view of one early-stop test: each stage's payloads and decisions.

    Attributes
    ----------
    key : str
        Test id without the cell parameter.
    settings : PbsSettings
        The test's settings.
    payloads : dict
        ``stage -> {(row, col): payload}``.
    reported : dict
        ``stage -> cells`` whose item finished (with or without a payload).
    looks : list of Look
        The decided stages.
    baseline : dict or None
        ``{(row, col): {rollout seed: failed}}`` of the baseline the early decision is against
        (``--pbs-baseline``; None: the single-run scan decides), and ``source`` its name.
    """

    key: str
    settings: PbsSettings
    payloads: dict[int, dict[Cell, CellPayload]] = field(default_factory=dict)
    reported: dict[int, set[Cell]] = field(default_factory=dict)
    looks: list[Look] = field(default_factory=list)
    baseline: dict[Cell, dict[int, bool]] | None = None
    source: str = ""

    def against(self, report: ReportJson, source: str) -> None:
        """Decide against a baseline run (same run seed: its outcomes pair with this run's)."""
        from pytest_pbs.core.gate import RunSummary

        self.baseline = RunSummary.from_report(dict(report), source).outcomes or {}
        self.source = source

    @property
    def stopped_at(self) -> int | None:
        """The stage that settled the verdict, or ``None`` while undecided."""
        if self.looks and self.looks[-1].decision != "continue":
            return self.looks[-1].stage
        return None

    def add(self, payload: CellPayload) -> None:
        """Store one stage item's payload (the last one wins for a cell reported twice)."""
        stage = int(payload.get("early_stage", 0) or 0)
        cell = (int(payload["row"]), int(payload["col"]))
        self.payloads.setdefault(stage, {})[cell] = payload
        self.reported.setdefault(stage, set()).add(cell)

    def mark(self, stage: int, cell: Cell) -> None:
        """A stage item finished without a payload (setup error, skipped)."""
        self.reported.setdefault(stage, set()).add(cell)

    def advance(self) -> bool:
        """Decide every stage whose cells have all reported; True when a stage was decided."""
        design = design_of(self.settings)
        n_cells = self.settings.grid**2
        before = len(self.looks)
        while self.stopped_at is None:
            stage = len(self.looks) + 1
            if stage > len(design.bounds) or len(self.reported.get(stage, ())) < n_cells:
                break
            if self.baseline is not None:
                pairs = [self._pairs(s) for s in range(1, stage + 1)]
                self.looks = baseline_looks(
                    pairs, baseline_design(self.settings), self.settings.seed
                )
            else:
                counts = [self._counts(s) for s in range(1, stage + 1)]
                self.looks = sequential_looks(counts, design, self.settings.seed)
        return len(self.looks) > before

    def _pairs(self, stage: int) -> StagePairs:
        """The stage's rollouts against the baseline's of the same cell and seed."""
        n = self.settings.grid
        worse, better, successes = (np.zeros((n, n), dtype=np.int64) for _ in range(3))
        rollouts = 0
        partners = self.baseline or {}
        for (row, col), payload in self.payloads.get(stage, {}).items():
            outcomes = partners.get((row, col), {})
            for record in payload["records"]:
                seed = record.get("seed")
                if record.get("error") is not None or not isinstance(seed, int):
                    continue
                if seed not in outcomes:
                    continue
                rollouts += 1
                now, before = bool(record["failed"]), outcomes[seed]
                worse[row, col] += now and not before
                better[row, col] += before and not now
                successes[row, col] += not before
        return StagePairs(worse, better, successes, rollouts)

    def strongest(self) -> list[Cell]:
        """The cells of the window whose rise against the baseline is largest (used stages)."""
        if self.baseline is None:
            return []
        pairs = [self._pairs(s) for s in range(1, self.used_stages() + 1)]
        worse = sum((p.worse for p in pairs), np.zeros((self.settings.grid,) * 2, np.int64))
        better = sum((p.better for p in pairs), np.zeros((self.settings.grid,) * 2, np.int64))
        return strongest_window(worse, better, self.settings.max_window)

    def _counts(self, stage: int) -> tuple[np.ndarray, np.ndarray]:
        n = self.settings.grid
        counts = np.zeros((n, n), dtype=np.int64)
        failures = np.zeros((n, n), dtype=np.int64)
        for (row, col), payload in self.payloads.get(stage, {}).items():
            for record in payload["records"]:
                if record.get("error") is None:
                    counts[row, col] += 1
                    failures[row, col] += bool(record["failed"])
        return counts, failures

    def used_stages(self) -> int:
        """Stages whose rollouts the statistics use: up to the deciding one, else all."""
        if self.stopped_at is not None:
            return self.stopped_at
        return max(self.payloads, default=0)

    def merged(self) -> dict[Cell, CellPayload]:
        """One payload per cell: its records over the used stages (later stages ignored)."""
        cells: dict[Cell, CellPayload] = {}
        for stage in range(1, self.used_stages() + 1):
            for cell, payload in sorted(self.payloads.get(stage, {}).items()):
                if cell not in cells:
                    merged = dict(payload)
                    merged["records"] = list(payload["records"])
                    cells[cell] = merged  # type: ignore[assignment]
                else:
                    cells[cell]["records"].extend(payload["records"])
                    if cells[cell].get("top_view") is None and payload.get("top_view"):
                        cells[cell]["top_view"] = payload["top_view"]
        return cells

    def ignored_rollouts(self) -> int:
        """Rollouts that ran after the deciding stage (only when a wait ran out)."""
        used = self.used_stages()
        return sum(
            len(p["records"])
            for stage, cells in self.payloads.items()
            if stage > used
            for p in cells.values()
        )

    def _acceptance(self, design: SequentialDesign) -> dict[str, object]:
        if self.baseline is not None:
            paired = baseline_design(self.settings)
            return {
                "statistic": "paired mixture (a 2x2 window failing rise more than the baseline)",
                "rise": paired.rise,
                "beta": paired.beta,
                "window": 2,
            }
        return {
            "statistic": design.acceptance,
            "rise": design.rise,
            "cell_rise": design.cell_rise,
            "beta": design.beta,
            "window": 2,
            "sides": [side for side, _ in acceptance_family(design)],
            "alternatives": design.alternatives,
        }

    def summary(self) -> dict[str, object]:
        """The report's ``early_stop`` section."""
        design = design_of(self.settings)
        budget = self.settings.grid**2 * self.settings.k
        last = self.looks[-1] if self.looks else None
        used = last.n_rollouts if last is not None else 0
        return {
            "stages": len(design.bounds),
            "rollouts_per_cell": [b for _, b in design.bounds],
            "stopped_at": self.stopped_at,
            "decision": None if last is None else last.decision,
            "n_rollouts": used,
            "budget": budget,
            "share_of_budget": used / budget if budget else None,
            "ignored_rollouts": self.ignored_rollouts(),
            "alpha": design.alpha,
            "spending": design.spending,
            "acceptance": self._acceptance(design),
            **(
                {
                    "against": self.source,
                    "strongest": {"cells": [list(c) for c in self.strongest()]},
                }
                if self.baseline is not None
                else {}
            ),
            "looks": [
                {
                    "stage": look.stage,
                    "rollouts_per_cell": look.k_per_cell,
                    "n_rollouts": look.n_rollouts,
                    "statistic": look.statistic,
                    "reject_boundary": _finite(look.reject_boundary),
                    "accept_statistic": _finite(look.accept_statistic),
                    "accept_boundary": _finite(look.accept_boundary),
                    "alpha_spent": look.alpha_spent,
                    "decision": look.decision,
                }
                for look in self.looks
            ],
        }


def _finite(value: float) -> float | None:
    return value if np.isfinite(value) else None
