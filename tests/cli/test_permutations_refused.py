"""``analyze`` refuses ``--permutations`` whose smallest p-value ``1/(R+1)`` exceeds alpha."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pytest_pbs.cli import main


@pytest.mark.parametrize(("permutations", "alpha"), [("1", "0.05"), ("10", "0.05"), ("8", "0.1")])
def test_analyze_refuses_permutations_that_cannot_reach_alpha(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], permutations: str, alpha: str
) -> None:
    log = tmp_path / "log.jsonl"
    # A 100%-vs-0% blind spot: with such R it would pass silently.
    lines = [{"x": 0.1 + 0.01 * i, "y": 0.1, "failed": True} for i in range(10)]
    lines += [{"x": 0.9 - 0.01 * i, "y": 0.9, "failed": False} for i in range(10)]
    log.write_text("".join(json.dumps(line) + "\n" for line in lines))
    code = main(
        ["analyze", str(log), "--grid", "3", "--permutations", permutations, "--alpha", alpha]
    )
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert f"R = {permutations}" in err and f"alpha = {alpha}" in err
