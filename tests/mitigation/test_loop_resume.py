"""``reuse`` finishes an interrupted PBS run with ``--pbs-resume`` (and only then)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pytest_pbs.errors import PbsInputError
from pytest_pbs.mitigation import loop
from pytest_pbs.mitigation.loop import LoopSettings


def _command(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, reuse: bool, interrupted: bool
) -> list[str]:
    """The pytest command ``pbs_run`` starts (a recording stand-in for ``subprocess.call``
    that writes no report, so ``pbs_run`` then refuses)."""
    seen: list[list[str]] = []

    def recording_call(command: list[str]) -> int:
        seen.append(command)
        return 2

    monkeypatch.setattr(loop.subprocess, "call", recording_call)
    out = tmp_path / "before"
    if interrupted:
        out.mkdir()  # what an interrupted run leaves: its folder, its journals, no report
    settings = LoopSettings(test="examples", policy=tmp_path / "ckpt", out=tmp_path, reuse=reuse)
    with pytest.raises(PbsInputError, match="exit code 2"):
        loop.pbs_run(settings, out, settings.policy, 0, log=lambda line: None)
    (command,) = seen
    return command


@pytest.mark.parametrize(
    ("reuse", "interrupted", "resumed"),
    [(True, True, True), (True, False, False), (False, True, False)],
)
def test_an_interrupted_run_is_resumed_only_under_reuse(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, reuse: bool, interrupted: bool, resumed: bool
) -> None:
    command = _command(monkeypatch, tmp_path, reuse, interrupted)
    assert ("--pbs-resume" in command) is resumed
    assert f"--pbs-report={tmp_path / 'before'}" in command
