"""What importing the plugin costs every pytest process (controller and each xdist worker)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_the_plugin_imports_no_scipy_torch_or_matplotlib() -> None:
    # The statistics import scipy where they run (at session end, in the controller): a
    # module-level scipy import anywhere under the plugin costs every worker about 0.6 s.
    code = (
        "import sys\n"
        "import pytest_pbs.plugin\n"
        "heavy = ('scipy', 'torch', 'matplotlib', 'mujoco', 'lerobot', 'ray', 'statsmodels')\n"
        "print(sorted(m for m in heavy if m in sys.modules))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    ).stdout
    assert out.strip().splitlines()[-1] == "[]"


_WARMED = ("scipy.special", "scipy.ndimage", "matplotlib", "matplotlib.backends.backend_agg")


def _modules_after_warm_up(with_reports: bool) -> tuple[list[str], list[str]]:
    """Which of ``_WARMED`` a fresh process has before and after the warm-up thread ran."""
    code = (
        "import json, sys\n"
        "from pytest_pbs.plugin.xdist import warm_up_session_end\n"
        f"names = {_WARMED!r}\n"
        "before = [m for m in names if m in sys.modules]\n"
        f"warm_up_session_end({with_reports}).join(timeout=60)\n"
        "print(json.dumps([before, [m for m in names if m in sys.modules]]))\n"
    )
    # matplotlib's font cache where make puts it, unless the caller says otherwise
    mpl = str(REPO / ".venv" / ".config" / "matplotlib")
    env = {"MPLCONFIGDIR": mpl, **os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    ).stdout
    before, after = json.loads(out.strip().splitlines()[-1])
    return before, after


@pytest.mark.slow
def test_the_warm_up_imports_what_the_session_end_needs() -> None:
    # the xdist controller runs it while the workers roll out: the statistics' scipy modules,
    # and matplotlib's when reports are written, are in place when the last cell comes in
    before, after = _modules_after_warm_up(True)
    assert before == []
    assert after == list(_WARMED)
    _, without_reports = _modules_after_warm_up(False)
    assert without_reports == ["scipy.special", "scipy.ndimage"]


def _modules_pytest_rewrote(extra_env: dict[str, str]) -> list[str]:
    """The modules a ``pytest --collect-only examples`` process (with every module of
    ``pytest_pbs`` imported by ``scripts/write_bytecode.py`` as a plugin) re-wrote from source
    instead of reading its cached rewritten bytecode, from pytest's own debug trace."""
    # without make test's PBS_REQUIRE_ALL: the LIBERO example skips outside its own venv
    env = {
        **{key: value for key, value in os.environ.items() if key != "PBS_REQUIRE_ALL"},
        "PYTHONPATH": os.pathsep.join([str(REPO / "scripts"), str(REPO)]),
        "PYTEST_DEBUG": "1",
        **extra_env,
    }
    command = [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider"]
    command += ["-p", "write_bytecode", "examples"]
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return [
        line.strip()
        for line in done.stderr.splitlines()
        if "rewriting " in line and "early skip" not in line and "conftest file" not in line
    ]


@pytest.mark.slow
def test_written_bytecode_leaves_a_pytest_process_nothing_to_rewrite() -> None:
    # Where PYTHONDONTWRITEBYTECODE is set pytest caches none of the modules it rewrites (every
    # plugin's, each test module): make writes that bytecode first, or every process re-wrote
    # all of it (0.55 s of CPU before its first test).
    written = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "write_bytecode.py"), "examples"],
        cwd=REPO, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert written.returncode == 0, written.stdout[-2000:] + written.stderr[-3000:]
    rewritten = _modules_pytest_rewrote({"PYTHONDONTWRITEBYTECODE": "1"})
    assert rewritten == []
    # the trace does name what pytest re-writes: with the bytecode looked for elsewhere, all
    control = _modules_pytest_rewrote(
        {"PYTHONDONTWRITEBYTECODE": "1", "PYTHONPYCACHEPREFIX": "/nonexistent-pbs"}
    )
    assert any("pytest_pbs/plugin/__init__.py" in line for line in control)
