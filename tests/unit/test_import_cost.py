"""What importing the plugin costs every pytest process (controller and each xdist worker)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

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
