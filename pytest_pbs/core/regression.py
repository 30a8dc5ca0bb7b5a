"""Release 0.1's comparison module, kept importable for one release: import the new paths.

Its contents moved by job: the gate, the per-cell comparison, the ``--pbs-compare-fail``
grammar and the report reader to :mod:`pytest_pbs.core.gate`; the multiple-testing
corrections to :mod:`pytest_pbs.core.stats.multiple_testing`; the two-sample tests to
:mod:`pytest_pbs.core.stats.two_sample`. Every name this module had resolves to the same
object there, but ``gate_scan`` (the one-sample scan of the current run alone, which the
two-sample gate replaced).
"""

from __future__ import annotations

from pytest_pbs.core.gate.baseline import (
    GATE_STREAM,
    BaselineGate,
    GlobalChange,
    RegionStatus,
    gate_against_baseline,
    known_cells,
)
from pytest_pbs.core.gate.cells import CellChange, compare_cells
from pytest_pbs.core.gate.compare_fail import FailExpression
from pytest_pbs.core.gate.runs import (
    PAIRING_SHARE,
    Cell,
    Pairing,
    RunSummary,
    check_compatible,
    pair_runs,
)
from pytest_pbs.core.stats.multiple_testing import (
    CORRECTIONS,
    adjust,
    benjamini_hochberg,
    holm,
    holm_levels,
    tarone_family,
)
from pytest_pbs.core.stats.two_sample import (
    GLOBAL_INDEPENDENT_TEST,
    INDEPENDENT_CELL_TEST,
    INDEPENDENT_CONTRAST_TEST,
    PAIRED_CELL_TEST,
    PAIRED_CONTRAST_TEST,
    independent_contrast_p,
    paired_contrast_p,
    rise_min_p,
    rise_p_value,
    sign_test_p,
)

__all__ = [
    "CORRECTIONS",
    "GATE_STREAM",
    "GLOBAL_INDEPENDENT_TEST",
    "INDEPENDENT_CELL_TEST",
    "INDEPENDENT_CONTRAST_TEST",
    "PAIRED_CELL_TEST",
    "PAIRED_CONTRAST_TEST",
    "PAIRING_SHARE",
    "BaselineGate",
    "Cell",
    "CellChange",
    "FailExpression",
    "GlobalChange",
    "Pairing",
    "RegionStatus",
    "RunSummary",
    "adjust",
    "benjamini_hochberg",
    "check_compatible",
    "compare_cells",
    "gate_against_baseline",
    "holm",
    "holm_levels",
    "independent_contrast_p",
    "known_cells",
    "pair_runs",
    "paired_contrast_p",
    "rise_min_p",
    "rise_p_value",
    "sign_test_p",
    "tarone_family",
]
