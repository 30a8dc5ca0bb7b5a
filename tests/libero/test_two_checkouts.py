"""The LIBERO example from two checkouts in turn: nothing either reads or writes in the home folder.

LIBERO keeps its config in ``$LIBERO_CONFIG_PATH/config.yaml`` and falls back to
``~/.libero/config.yaml``, which holds the absolute paths of whichever checkout wrote it. Here
each checkout is a copy of ``pytest_pbs/`` and ``examples/libero/`` in a folder of its own, run
by this venv's Python with a fresh home folder that already holds a ``~/.libero/config.yaml``
naming checkout A (as a first clone on the same machine would have left it). Checkout A runs the
example, is deleted, then checkout B runs it: both complete, and the home folder is left as it
was (the stale config unread and unchanged, nothing new written).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

from pytest_pbs.errors import PbsMissingExtraError  # noqa: E402
from pytest_pbs.sim.libero import ensure_libero_config  # noqa: E402

try:
    ensure_libero_config()
except PbsMissingExtraError as exc:
    pytest.skip(
        f"LIBERO lives in its own venv: run `make setup-libero` and "
        f"`.venv-libero/bin/python -m pytest tests/libero` ({exc})",
        allow_module_level=True,
    )

REPO = Path(__file__).resolve().parents[2]
_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "checkpoints")
#: Variables that would point LIBERO, matplotlib or caches somewhere other than the home folder
#: under test, or this process's own package in place of the checkout's.
_CLEARED = ("LIBERO_CONFIG_PATH", "PYTHONPATH", "MPLCONFIGDIR", "HF_HOME", "TORCH_HOME")


def _checkout(root: Path) -> Path:
    """A copy of what the LIBERO example needs from a checkout: the package and the example."""
    shutil.copytree(REPO / "pytest_pbs", root / "pytest_pbs", ignore=_IGNORE)
    shutil.copytree(REPO / "examples" / "libero", root / "examples" / "libero", ignore=_IGNORE)
    return root


def _environment(checkout: Path, home: Path) -> dict[str, str]:
    env = {
        key: value
        for key, value in os.environ.items()
        if key not in _CLEARED and not key.startswith("XDG_")
    }
    env.update(
        HOME=str(home),
        PYTHONPATH=str(checkout),
        MUJOCO_GL=env.get("MUJOCO_GL", "egl"),
        PBS_LIBERO_HORIZON="8",
        PBS_LIBERO_IMAGE_SIZE="32",
    )
    return env


def _run_example(checkout: Path, home: Path) -> subprocess.CompletedProcess[str]:
    env = _environment(checkout, home)
    where = subprocess.run(
        [sys.executable, "-c", "import pytest_pbs; print(pytest_pbs.__file__)"],
        env=env,
        cwd=checkout,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert Path(where).is_relative_to(checkout), f"pytest_pbs came from {where}, not {checkout}"
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "examples/libero",
            "-p",
            "no:xdist",
            "-p",
            "no:cacheprovider",
            "--pbs-grid=2",
            "--pbs-k=1",
            "--pbs-permutations=0",
            "--pbs-policy=reach-down",  # the stand-in: this checks paths, not a policy
            "-q",
        ],
        env=env,
        cwd=checkout,
        capture_output=True,
        text=True,
        timeout=600,
    )


def _files(folder: Path) -> dict[str, bytes]:
    return {
        str(path.relative_to(folder)): path.read_bytes()
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


def test_example_from_two_checkouts_in_turn(tmp_path: Path) -> None:
    a = _checkout(tmp_path / "checkout-a")
    b = _checkout(tmp_path / "checkout-b")
    home = tmp_path / "home"
    stale = home / ".libero" / "config.yaml"
    stale.parent.mkdir(parents=True)
    gone = a / ".venv-libero" / "lib" / "libero"
    stale.write_text(
        "".join(
            f"{key}: {gone / key}\n"
            for key in ("benchmark_root", "bddl_files", "init_states", "datasets", "assets")
        )
    )
    before = _files(home)

    first = _run_example(a, home)
    assert first.returncode in (0, 1), first.stdout[-3000:] + first.stderr[-3000:]
    assert "4 passed" in first.stdout, first.stdout[-3000:]
    shutil.rmtree(a)

    second = _run_example(b, home)
    assert second.returncode in (0, 1), second.stdout[-3000:] + second.stderr[-3000:]
    assert "4 passed" in second.stdout, second.stdout[-3000:]
    after = _files(home)
    assert after == before, f"written to the home folder: {sorted(set(after) - set(before))}"
