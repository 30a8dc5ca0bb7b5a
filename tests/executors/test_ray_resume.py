"""``--pbs-executor=ray`` with ``--pbs-resume``: the rollouts the journal holds are not run
again, on any actor (a real loopback Ray cluster through pytest subprocesses)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "faults"))

import fault_run_helpers as frh

pytestmark = pytest.mark.slow


def test_a_ray_resume_runs_only_the_rollouts_the_journal_lacks(
    tmp_path: Path, ray_env: Path
) -> None:
    pytest.importorskip("ray")
    outcome = frh.ray_resume(tmp_path)
    assert outcome.survived and outcome.lost == 0 and outcome.redone == 0, outcome
