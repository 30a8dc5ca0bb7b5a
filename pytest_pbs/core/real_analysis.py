"""The simulated map corrected by real trials: rates per stratum, the contrast, agreement.

:func:`analyse` turns a :class:`~pytest_pbs.core.real_trials.TrialPlan`, the outcomes read from
its CSV and the report the plan came from into a :class:`RealAnalysis`: for the blind spot and
for the rest of the table, the real failure rate estimated by prediction-powered inference
(the simulated rollouts corrected by the paired real trials) beside the real-only estimate;
whether the blind spot is confirmed on the robot; and how well simulation and reality agree.
Pure computing; :mod:`pytest_pbs.report.real_panel` writes it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from pytest_pbs.core.real_trials import STRATA, Outcome, TrialPlan
from pytest_pbs.core.stats import sim2real
from pytest_pbs.core.stats.sim2real import Contrast, RateEstimate

__all__ = ["Agreement", "CellAgreement", "RealAnalysis", "StratumResult", "across", "analyse"]

RESULTS_KIND = "pytest-pbs real-trial results"


@dataclass(frozen=True)
class StratumResult:
    """One stratum (``region`` or ``outside``): simulation, real trials, and the estimates.

    Attributes
    ----------
    stratum : str
        ``"region"`` or ``"outside"``.
    planned, done, failures : int
        Trials on the sheet, trials with an outcome, real failures among them.
    sim_n, sim_failures : int
        Simulated rollouts of the stratum and their failures (the whole map's).
    ppi, ppi_finite, real_only, real_exact : RateEstimate
        Power-tuned PPI (CLT interval, the one the verdict uses); plain PPI with its
        finite-sample interval; the real trials alone (Agresti--Coull) and exactly
        (Clopper--Pearson).
    """

    stratum: str
    planned: int
    done: int
    failures: int
    sim_n: int
    sim_failures: int
    ppi: RateEstimate
    ppi_finite: RateEstimate
    real_only: RateEstimate
    real_exact: RateEstimate

    @property
    def sim_rate(self) -> float:
        """The simulated failure rate of the stratum."""
        return self.sim_failures / self.sim_n if self.sim_n else math.nan


@dataclass(frozen=True)
class CellAgreement:
    """One cell with real trials: its simulated rate and its real outcomes."""

    row: int
    col: int
    sim_fr: float
    real_n: int
    real_failures: int

    @property
    def real_fr(self) -> float:
        """Real failures over real trials."""
        return self.real_failures / self.real_n


@dataclass(frozen=True)
class Agreement:
    """How well the simulator predicts the real outcomes.

    Attributes
    ----------
    pair_r : float or None
        Pearson r (phi) between each real outcome and its simulated partner's: what PPI uses.
    n_pairs : int
        Real trials with an outcome.
    cell_r : float or None
        Pearson r between the simulated and the real failure rates of the cells with trials.
    cell_mmrv : float or None
        Mean maximum rank violation of the same cells (0: ordered alike).
    cells : tuple of CellAgreement
        The cells with real trials.
    """

    pair_r: float | None
    n_pairs: int
    cell_r: float | None
    cell_mmrv: float | None
    cells: tuple[CellAgreement, ...]


@dataclass(frozen=True)
class RealAnalysis:
    """Everything ``pytest-pbs real`` reports (see the module docstring).

    Attributes
    ----------
    strata : dict
        ``"region"`` and ``"outside"`` -> :class:`StratumResult`.
    real_contrast, ppi_contrast : Contrast
        Region minus outside on the real trials alone, and by PPI.
    agreement : Agreement
        Sim-real agreement.
    pending : tuple of str
        Trials of the sheet without an outcome yet.
    alpha : float
        One minus the intervals' coverage.
    """

    strata: Mapping[str, StratumResult]
    real_contrast: Contrast
    ppi_contrast: Contrast
    agreement: Agreement
    pending: tuple[str, ...]
    alpha: float

    @property
    def confirmed(self) -> bool:
        """Whether the blind spot is confirmed: the PPI contrast's interval is above 0."""
        return self.ppi_contrast.confirmed

    @property
    def verdict(self) -> str:
        """``"confirmed"``, ``"not confirmed"`` or ``"no real trials yet"``."""
        if any(self.strata[s].done == 0 for s in STRATA):
            return "no real trials yet"
        return "confirmed" if self.confirmed else "not confirmed"

    def to_json(self) -> dict[str, Any]:
        """The results document (``pytest_pbs/schemas/real-results.schema.json``)."""

        def clean(value: Any) -> Any:
            if isinstance(value, float):
                return value if math.isfinite(value) else None
            if isinstance(value, dict):
                return {k: clean(v) for k, v in value.items()}
            if isinstance(value, (list, tuple)):
                return [clean(v) for v in value]
            return value

        strata = {}
        for name, result in self.strata.items():
            entry = asdict(result)
            entry["sim_rate"] = result.sim_rate
            strata[name] = entry
        cells = [{**asdict(c), "real_fr": c.real_fr} for c in self.agreement.cells]
        body = {
            "kind": RESULTS_KIND,
            "version": 1,
            "alpha": self.alpha,
            "verdict": self.verdict,
            "confirmed": self.confirmed,
            "strata": strata,
            "contrast": {"real_only": asdict(self.real_contrast), "ppi": asdict(self.ppi_contrast)},
            "agreement": {**asdict(self.agreement), "cells": cells},
            "pending": list(self.pending),
        }
        cleaned: dict[str, Any] = clean(body)
        return cleaned


def _stratum(
    name: str, plan: TrialPlan, outcomes: Sequence[Outcome], alpha: float
) -> StratumResult:
    planned = [t for t in plan.trials if t.stratum == name]
    done = [o for o in outcomes if o.trial.stratum == name and o.failed is not None]
    y = np.array([float(bool(o.failed)) for o in done])
    f = np.array([float(o.trial.sim_failed) for o in done])
    sim_n, sim_failures = plan.sim_counts[name]
    # The unpaired rollouts: every partner on the sheet (run or not) is left out of them.
    free_n = sim_n - len(planned)
    free_failures = sim_failures - sum(t.sim_failed for t in planned)
    f_sim = np.concatenate([np.ones(free_failures), np.zeros(free_n - free_failures)])
    return StratumResult(
        stratum=name,
        planned=len(planned),
        done=len(done),
        failures=int(y.sum()),
        sim_n=sim_n,
        sim_failures=sim_failures,
        ppi=sim2real.ppi_rate(y, f, f_sim, alpha),
        ppi_finite=sim2real.ppi_rate_finite(y, f, f_sim, alpha),
        real_only=sim2real.real_only_rate(y, alpha),
        real_exact=sim2real.real_only_exact(y, alpha),
    )


def _agreement(outcomes: Sequence[Outcome], report: Mapping[str, Any]) -> Agreement:
    done = [o for o in outcomes if o.failed is not None]
    pair_r = sim2real.pearson_r(
        [float(o.trial.sim_failed) for o in done], [float(bool(o.failed)) for o in done]
    )
    sim_fr = {(int(c["row"]), int(c["col"])): c.get("fr") for c in report["cells"]}
    tally: dict[tuple[int, int], list[int]] = {}
    for o in done:
        counts = tally.setdefault(o.trial.cell, [0, 0])
        counts[0] += 1
        counts[1] += int(bool(o.failed))
    cells = tuple(
        CellAgreement(cell[0], cell[1], float(sim_fr[cell]), n, k)
        for cell, (n, k) in sorted(tally.items())
        if sim_fr.get(cell) is not None
    )
    sims = [c.sim_fr for c in cells]
    reals = [c.real_fr for c in cells]
    return Agreement(
        pair_r, len(done), sim2real.pearson_r(sims, reals), sim2real.mmrv(sims, reals), cells
    )


def analyse(
    plan: TrialPlan,
    outcomes: Sequence[Outcome],
    report: Mapping[str, Any],
    alpha: float | None = None,
) -> RealAnalysis:
    """Correct the simulated map with the real outcomes (see the module docstring).

    Parameters
    ----------
    plan
        The plan the sheet came from.
    outcomes
        Its CSV's rows (:func:`~pytest_pbs.core.real_trials.read_outcomes`); rows without an
        outcome are pending and left out.
    report
        The report the plan was drawn from (per-cell simulated rates, for the agreement).
    alpha
        One minus the intervals' coverage; default the plan's.
    """
    level = float(plan.meta.get("alpha", 0.05)) if alpha is None else float(alpha)
    strata = {name: _stratum(name, plan, outcomes, level) for name in STRATA}
    done = [o for o in outcomes if o.failed is not None]
    y_in = [float(bool(o.failed)) for o in done if o.trial.stratum == "region"]
    y_out = [float(bool(o.failed)) for o in done if o.trial.stratum == "outside"]
    answered = {o.trial.id for o in done}
    return RealAnalysis(
        strata=strata,
        real_contrast=sim2real.real_contrast(y_in, y_out, level),
        ppi_contrast=sim2real.ppi_contrast(strata["region"].ppi, strata["outside"].ppi),
        agreement=_agreement(outcomes, report),
        pending=tuple(t.id for t in plan.trials if t.id not in answered),
        alpha=level,
    )


def overall_real_rate(analysis: RealAnalysis) -> float:
    """The table's real failure rate: the strata's real-only rates weighted by their area.

    Each stratum weighs by its simulated rollouts (the map draws the same number per cell).
    """
    total = sum(analysis.strata[s].sim_n for s in STRATA)
    return sum(
        analysis.strata[s].sim_n / total * analysis.strata[s].real_only.estimate for s in STRATA
    )


def across(sim_rates: Sequence[float], analyses: Sequence[RealAnalysis]) -> dict[str, Any]:
    """Agreement over several policies or rounds: Pearson r and MMRV of their failure rates.

    ``sim_rates[i]`` is report ``i``'s simulated FR, compared with the real rate of
    :func:`overall_real_rate`.
    """
    real = [overall_real_rate(a) for a in analyses]
    return {
        "n": len(real),
        "sim_fr": list(sim_rates),
        "real_fr": real,
        "pearson_r": sim2real.pearson_r(sim_rates, real),
        "mmrv": sim2real.mmrv(sim_rates, real),
    }
