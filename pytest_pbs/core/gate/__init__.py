"""Comparing PBS runs: the baseline gate, the per-cell comparison, the ``--pbs-compare-fail``
grammar, and what they read from a report.

- :mod:`~pytest_pbs.core.gate.runs`: :class:`RunSummary` (a report as a comparison reads it),
  compatibility checks, pairing of two runs with the same run seed;
- :mod:`~pytest_pbs.core.gate.baseline`: :func:`gate_against_baseline` (``--pbs-baseline``);
- :mod:`~pytest_pbs.core.gate.family`: :func:`gate_against_family` (several ``--pbs-baseline``:
  a family of retrained checkpoints);
- :mod:`~pytest_pbs.core.gate.cells`: :func:`compare_cells` (``pytest-pbs compare``);
- :mod:`~pytest_pbs.core.gate.compare_fail`: :class:`FailExpression` (``--pbs-compare-fail``).

The tests themselves are in :mod:`pytest_pbs.core.stats.two_sample` and
:mod:`pytest_pbs.core.stats.multiple_testing`.
"""

from pytest_pbs.core.gate.baseline import (
    GATE_STREAM,
    BaselineGate,
    GlobalChange,
    RegionStatus,
    gate_against_baseline,
    known_cells,
    known_regions,
)
from pytest_pbs.core.gate.cells import CellChange, compare_cells
from pytest_pbs.core.gate.compare_fail import FailExpression
from pytest_pbs.core.gate.family import FamilyChange, FamilyGate, gate_against_family
from pytest_pbs.core.gate.runs import (
    PAIRING_SHARE,
    Pairing,
    RunSummary,
    check_compatible,
    pair_runs,
)

__all__ = [
    "GATE_STREAM",
    "PAIRING_SHARE",
    "BaselineGate",
    "CellChange",
    "FailExpression",
    "FamilyChange",
    "FamilyGate",
    "GlobalChange",
    "Pairing",
    "RegionStatus",
    "RunSummary",
    "check_compatible",
    "compare_cells",
    "gate_against_baseline",
    "gate_against_family",
    "known_cells",
    "known_regions",
    "pair_runs",
]
