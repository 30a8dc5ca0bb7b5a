"""Real trials of a simulated map: choosing them, reading their outcomes, correcting the map.

``pytest-pbs trials`` builds a :class:`TrialPlan` from a report and its rollout log: real trials
drawn from the simulated rollouts of the blind spot (stratum ``region``) and of the rest of the
table (``outside``, the control set), each at the very position and seed of the rollout it was
drawn from (its simulated *partner*), in a random order, each with a blinding code.
``pytest-pbs real`` reads the filled CSV (:func:`read_outcomes`) and :func:`analyse` corrects
the simulated rates with the real outcomes (:mod:`pytest_pbs.core.stats.sim2real`).

Pure: no simulator, no plotting; files are read here and written by ``pytest_pbs.report``.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.stats import sim2real
from pytest_pbs.errors import PbsInputError

__all__ = [
    "PLAN_KIND",
    "STRATA",
    "Outcome",
    "Trial",
    "TrialPlan",
    "build_plan",
    "check_plan_matches",
    "parse_outcomes",
    "read_outcomes",
    "read_plan",
]

PLAN_KIND = "pytest-pbs real-trial plan"
#: The two strata: the blind spot's cells and the control set (every other cell).
STRATA = ("region", "outside")
#: Letters of the blinding codes (no 0/O, 1/I/L look-alikes).
_CODE_ALPHABET = "ACDEFGHJKMNPQRTUVWXY34679"
#: Stream word of the plan's random draws (apart from every rollout seed).
_PLAN_STREAM = 0x7121A1
#: The CSV's columns, in order.
CSV_COLUMNS = ("trial_id", "code", "outcome", "note")


@dataclass(frozen=True)
class Trial:
    """One real trial of the sheet.

    Attributes
    ----------
    id : str
        ``T01``, ``T02``, ... in the order the trials are to be run.
    code : str
        Blinding code: whoever scores the outcome sees this, not the stratum.
    stratum : str
        ``"region"`` or ``"outside"`` (kept off the sheet).
    x, y : float
        Distractor position, scene frame, metres.
    cell : tuple of int
        ``(row, col)`` of the search grid.
    seed : int
        Seed of the simulated partner rollout (the scene's reset draws: target, bowl, start).
    sim_failed : bool
        Outcome of the simulated partner (kept off the sheet).
    """

    id: str
    code: str
    stratum: str
    x: float
    y: float
    cell: tuple[int, int]
    seed: int
    sim_failed: bool

    def to_json(self) -> dict[str, Any]:
        """The trial as a plan entry."""
        return {
            "id": self.id,
            "code": self.code,
            "stratum": self.stratum,
            "x": self.x,
            "y": self.y,
            "cell": list(self.cell),
            "seed": self.seed,
            "sim_failed": self.sim_failed,
        }


@dataclass(frozen=True)
class TrialPlan:
    """The real trials chosen from one report, and what the simulation said about their strata.

    Attributes
    ----------
    trials : tuple of Trial
        In run order.
    sim_counts : dict
        ``stratum -> (rollouts, failures)`` of the simulated map (errors left out).
    region_cells : tuple of (int, int)
        The blind spot's cells.
    meta : dict
        ``grid``, ``workspace``, ``seed``, ``alpha``, the report's ``test`` / ``scene`` /
        ``policy`` / ``instruction`` / ``source`` / ``n_rollouts`` / ``fr``, and the allocation.
    """

    trials: tuple[Trial, ...]
    sim_counts: Mapping[str, tuple[int, int]]
    region_cells: tuple[tuple[int, int], ...]
    meta: Mapping[str, Any]

    def to_json(self) -> dict[str, Any]:
        """The plan document (``pytest_pbs/schemas/trial-plan.schema.json``)."""
        return {
            "kind": PLAN_KIND,
            "version": 1,
            **dict(self.meta),
            "region_cells": [list(c) for c in self.region_cells],
            "sim": {
                s: {"n": self.sim_counts[s][0], "failures": self.sim_counts[s][1]} for s in STRATA
            },
            "trials": [t.to_json() for t in self.trials],
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TrialPlan:
        """The plan of a document already checked against its schema."""
        trials = tuple(
            Trial(
                id=str(t["id"]),
                code=str(t["code"]),
                stratum=str(t["stratum"]),
                x=float(t["x"]),
                y=float(t["y"]),
                cell=(int(t["cell"][0]), int(t["cell"][1])),
                seed=int(t["seed"]),
                sim_failed=bool(t["sim_failed"]),
            )
            for t in data["trials"]
        )
        counts = {s: (int(data["sim"][s]["n"]), int(data["sim"][s]["failures"])) for s in STRATA}
        cells = tuple((int(r), int(c)) for r, c in data["region_cells"])
        skip = {"kind", "version", "region_cells", "sim", "trials"}
        meta = {k: v for k, v in data.items() if k not in skip}
        return cls(trials, counts, cells, meta)


def _codes(count: int, rng: np.random.Generator) -> list[str]:
    codes: list[str] = []
    while len(codes) < count:
        code = "".join(rng.choice(list(_CODE_ALPHABET), 4))
        if code not in codes:
            codes.append(code)
    return codes


def _region_cells(report: Mapping[str, Any]) -> tuple[tuple[int, int], ...]:
    cells = sorted({(int(r), int(c)) for region in report["regions"] for r, c in region["cells"]})
    if not cells:
        raise PbsInputError(
            "the report found no blind spot (no region): there is nothing to confirm on the "
            "robot. Run more rollouts, or check the map first"
        )
    return tuple(cells)


def _strata(
    records: Sequence[RolloutRecord], region: set[tuple[int, int]]
) -> dict[str, list[RolloutRecord]]:
    usable = [r for r in records if not r.is_error and r.cell is not None and r.seed is not None]
    if not usable:
        raise PbsInputError(
            "the rollout log has no rollout with a cell and a seed: a trial needs the seed of "
            "its simulated partner (write the log with pytest-pbs 0.x or later)"
        )
    return {
        "region": [r for r in usable if r.cell in region],
        "outside": [r for r in usable if r.cell not in region],
    }


def _draw_trials(
    strata: Mapping[str, Sequence[RolloutRecord]],
    wanted: Mapping[str, int],
    rng: np.random.Generator,
) -> list[Trial]:
    """Sample each stratum's rollouts without replacement, shuffle, number and code them."""
    chosen: list[tuple[str, RolloutRecord]] = []
    for stratum in STRATA:
        pool = strata[stratum]
        if wanted[stratum] > len(pool):
            raise PbsInputError(
                f"{wanted[stratum]} trials asked of stratum {stratum!r}, which has only "
                f"{len(pool)} simulated rollouts to pair them with; ask for fewer trials"
            )
        picks = rng.choice(len(pool), wanted[stratum], replace=False)
        chosen += [(stratum, pool[int(i)]) for i in sorted(picks)]
    order = rng.permutation(len(chosen))
    codes = _codes(len(chosen), rng)
    width = max(2, len(str(len(chosen))))
    trials = []
    for rank, index in enumerate(order, start=1):
        stratum, record = chosen[int(index)]
        assert record.cell is not None and record.seed is not None
        trials.append(
            Trial(
                f"T{rank:0{width}d}",
                codes[rank - 1],
                stratum,
                record.x,
                record.y,
                record.cell,
                record.seed,
                bool(record.failed),
            )
        )
    return trials


def build_plan(
    report: Mapping[str, Any],
    records: Sequence[RolloutRecord],
    *,
    total: int | None = None,
    half_width: float | None = None,
    seed: int = 0,
    alpha: float = 0.05,
    source: str | None = None,
) -> TrialPlan:
    """Choose the real trials of one report (see the module docstring).

    Parameters
    ----------
    report
        The report (its ``regions`` define the blind spot).
    records
        Its rollout log: trials are drawn from these rollouts, without replacement, uniformly
        within each stratum, so each real trial has the simulated partner it was drawn from.
    total, half_width
        Exactly one: the number of trials to split between the strata, or the real-only
        interval half-width to size each stratum for
        (:func:`~pytest_pbs.core.stats.sim2real.allocate_trials`).
    seed
        Seed of the draws, the order and the codes.
    alpha
        One minus the intervals' coverage (planning and, later, reporting).
    source
        The report's file name, kept in the plan.

    Raises
    ------
    PbsInputError
        If the report has no blind spot, the log no usable rollout, or a stratum too few
        rollouts for the trials asked of it.
    """
    cells = _region_cells(report)
    strata = _strata(records, set(cells))
    counts = {s: (len(strata[s]), sum(r.failed for r in strata[s])) for s in STRATA}
    rates = [counts[s][1] / counts[s][0] if counts[s][0] else 0.0 for s in STRATA]
    try:
        plan = sim2real.allocate_trials(*rates, total=total, half_width=half_width, alpha=alpha)
    except ValueError as exc:
        raise PbsInputError(f"cannot size the trials: {exc}") from None
    wanted = {"region": plan.n_region, "outside": plan.n_outside}
    trials = _draw_trials(strata, wanted, np.random.default_rng([int(seed), _PLAN_STREAM]))
    meta = {
        "source": source,
        "test": report.get("test"),
        "scene": report.get("scene"),
        "policy": report.get("policy"),
        "instruction": report.get("instruction"),
        "grid": int(report["grid"]),
        "workspace": [float(v) for v in report["workspace"]],
        "n_rollouts": int(report["n_rollouts"]),
        "fr": float(report["fr"]),
        "seed": int(seed),
        "alpha": float(alpha),
        "allocation": {
            "asked": {"total": total, "half_width": half_width},
            "planning_rates": list(plan.planning_rates),
            "expected_half_width": {
                "region": plan.half_width_region,
                "outside": plan.half_width_outside,
            },
        },
    }
    return TrialPlan(tuple(trials), counts, cells, meta)


def check_plan_matches(plan: TrialPlan, report: Mapping[str, Any], where: str) -> None:
    """Refuse a report other than the one the plan was drawn from (grid, rollouts, regions)."""
    same = (
        int(report["grid"]) == int(plan.meta["grid"])
        and int(report["n_rollouts"]) == int(plan.meta["n_rollouts"])
        and [float(v) for v in report["workspace"]] == list(plan.meta["workspace"])
    )
    if not same:
        raise PbsInputError(
            f"{where}: the trial plan was drawn from another report ({plan.meta.get('source')}: "
            f"grid {plan.meta['grid']}, {plan.meta['n_rollouts']} rollouts); give that report, "
            "or make a new sheet from this one"
        )


@dataclass(frozen=True)
class Outcome:
    """One filled row of the trial CSV.

    Attributes
    ----------
    trial : Trial
        The planned trial.
    failed : bool or None
        1 in the CSV (the task failed), 0 (it succeeded); ``None``: not run yet (empty).
    note : str
        Free text.
    line : int
        Line of the CSV.
    """

    trial: Trial
    failed: bool | None
    note: str
    line: int


def _header(rows: list[list[str]], where: str) -> dict[str, int]:
    if not rows:
        raise PbsInputError(f"{where}: empty file; expected the header {','.join(CSV_COLUMNS)}")
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in ("trial_id", "outcome") if c not in header]
    if missing:
        raise PbsInputError(
            f"{where}:1: the header {rows[0]!r} lacks {', '.join(missing)}; expected "
            f"{','.join(CSV_COLUMNS)} (the file 'pytest-pbs trials' wrote)"
        )
    return {name: header.index(name) for name in CSV_COLUMNS if name in header}


def parse_outcomes(text: str, plan: TrialPlan, where: str) -> list[Outcome]:
    """Check the CSV text strictly against ``plan``; every bad row is named.

    Raises
    ------
    PbsInputError
        Listing each problem as ``FILE:LINE: ...`` with the value found: an unknown trial id,
        an outcome other than 0, 1 or empty, a trial given twice, a blinding code that is not
        the trial's.
    """
    rows = list(csv.reader(io.StringIO(text.removeprefix("\ufeff"))))  # a spreadsheet's BOM
    columns = _header(rows, where)
    by_id = {t.id: t for t in plan.trials}
    seen: dict[str, int] = {}
    problems: list[str] = []
    outcomes: list[Outcome] = []
    for line, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue

        def value(name: str, row: list[str] = row) -> str:
            index = columns.get(name)
            return row[index].strip() if index is not None and index < len(row) else ""

        trial_id, raw = value("trial_id"), value("outcome")
        trial = by_id.get(trial_id)
        if trial is None:
            ids = f"{plan.trials[0].id}..{plan.trials[-1].id}" if plan.trials else "none"
            problems.append(f"{where}:{line}: unknown trial id {trial_id!r} (the plan has {ids})")
            continue
        if trial_id in seen:
            problems.append(
                f"{where}:{line}: trial {trial_id} appears again (first at line {seen[trial_id]})"
            )
            continue
        seen[trial_id] = line
        code = value("code")
        if code and code.upper() != trial.code:
            problems.append(
                f"{where}:{line}: code {code!r} is not trial {trial_id}'s code {trial.code!r}"
            )
        if raw not in ("", "0", "1"):
            problems.append(
                f"{where}:{line}: outcome {raw!r} of trial {trial_id} must be 1 (failed), "
                "0 (succeeded) or empty (not run yet)"
            )
            continue
        failed = None if raw == "" else raw == "1"
        outcomes.append(Outcome(trial, failed, value("note"), line))
    if problems:
        raise PbsInputError(f"{len(problems)} bad row(s) in the trial CSV:\n" + "\n".join(problems))
    return outcomes


def read_outcomes(path: str | Path, plan: TrialPlan) -> list[Outcome]:
    """:func:`parse_outcomes` of the file at ``path``."""
    from pytest_pbs.core.files import read_text

    return parse_outcomes(read_text(path, "trial CSV"), plan, str(path))


def read_plan(path: str | Path) -> TrialPlan:
    """Read and check a plan written by ``pytest-pbs trials`` (``trials.plan.json``).

    Raises
    ------
    PbsInputError
        If the file is missing, not JSON or breaks the plan's schema, naming file and field.
    """
    from pytest_pbs.core.files import read_json_document

    data = read_json_document(path, "trial-plan")
    plan = TrialPlan.from_json(data)
    ids = [t.id for t in plan.trials]
    if len(set(ids)) != len(ids):
        raise PbsInputError(f"{path}: not a valid pytest-pbs real-trial plan: a trial id repeats")
    return plan
