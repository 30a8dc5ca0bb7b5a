"""The README's first test, as written, on the bundled tabletop scene: its marker gives neither
``workspace=`` nor ``feasible=``, so ``pbs_cell.run`` takes the scene's own and no placement is
rejected. (With a marker workspace of (-0.25, 0.25, -0.20, 0.20) and no feasibility test, as
the README's example had before, 11.6% of a 7 x 7, K = 20 run's placements were rejected,
over the 10% error limit, and the verdict was "the set-up is broken".)

The test file and the command line are read from ``README.md`` itself, so the test follows it.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

README = Path(__file__).resolve().parents[2] / "README.md"


def _first_test_and_command() -> tuple[str, list[str]]:
    """The README's first ``python`` block that marks a pbs test, and the ``pytest`` command
    of the ``bash`` block after it."""
    text = README.read_text(encoding="utf-8")
    blocks = re.findall(r"```(\w+)\n(.*?)```", text, flags=re.S)
    index, code = next((i, b) for i, (lang, b) in enumerate(blocks) if "mark.pbs" in b)
    command = next(b for lang, b in blocks[index + 1 :] if lang == "bash" and "pytest " in b)
    line = next(line for line in command.splitlines() if line.startswith("pytest "))
    return code, shlex.split(line)[1:]


def test_the_readme_first_test_runs_as_written(pytester: pytest.Pytester) -> None:
    pytest.importorskip("mujoco")
    pytest.importorskip("xdist")
    from pytest_pbs.sim import load_scene

    code, args = _first_test_and_command()
    assert "workspace=" not in code and "feasible=" not in code
    folder = pytester.path / "tests" / "pbs"
    folder.mkdir(parents=True)
    (folder / "test_expert_pbs.py").write_text(code)
    result = pytester.runpytest_subprocess(*args)
    assert result.ret == 0, result.stdout.str()
    report = json.loads(next((pytester.path / "pbs-report").glob("*.report.json")).read_text())
    scene = load_scene("tabletop", cameras=())
    assert report["workspace"] == list(scene.workspace.as_tuple())
    assert report["n_errors"] == 0 and report["n_rollouts"] > 0
    assert not any("set-up is broken" in r for r in report["verdict"]["reasons"])
