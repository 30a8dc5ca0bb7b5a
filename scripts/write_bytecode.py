"""Write the bytecode this repository's processes read, so that none compiles it from source.

Where ``PYTHONDONTWRITEBYTECODE`` is set (many CI images and containers set it, and so does
this project's development machine), Python caches no bytecode, and neither does pytest for the
modules it rewrites for assertions: every module of every installed pytest plugin (pytest-pbs,
xdist, hypothesis, anyio, platformdirs) and every test module and ``conftest.py``. Every pytest
process (the controller, each xdist worker, each subprocess test) then parsed and compiled all
of them afresh, 0.55 s of CPU before its first test. Python and pytest both read bytecode that
is already there, though, whatever the variable says; this script writes it:

1. ``compileall`` of ``pytest_pbs/`` (the bytecode ``pytest-pbs serve``, the CLI and other
   processes without pytest read);
2. per folder given, one ``pytest --collect-only`` with writing on, so pytest writes its
   rewritten bytecode (``__pycache__/*-pytest-*.pyc``) of the plugins and of the folder's
   tests; the first also loads this file as a plugin, which imports every module of
   ``pytest_pbs`` through pytest's import hook.

Each folder is collected in a process of its own (test modules of two folders may share a
name). Both steps only add missing or stale files; run it again after the sources change::

    .venv/bin/python scripts/write_bytecode.py examples tests
"""

from __future__ import annotations

import compileall
import importlib
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def pytest_configure() -> None:
    """As a pytest plugin (``-p write_bytecode``): import every module of ``pytest_pbs`` once
    pytest's assertion-rewriting import hook is in place, so that pytest writes their bytecode."""
    import pytest_pbs

    imported, not_importable = 0, []
    for module in pkgutil.walk_packages(pytest_pbs.__path__, "pytest_pbs."):
        try:
            importlib.import_module(module.name)
        # An optional extra missing here (LIBERO in the main venv) or one at another version:
        # this module's bytecode is not written, and whatever is wrong shows in the run itself.
        except Exception as error:
            not_importable.append(f"{module.name} ({type(error).__name__})")
        else:
            imported += 1
    missing = f"; not importable here: {', '.join(not_importable)}" if not_importable else ""
    print(f"[bytecode] pytest_pbs: {imported} modules imported{missing}", flush=True)


def main(folders: list[str]) -> int:
    """Write the package's plain bytecode, then pytest's rewritten bytecode per folder.

    Parameters
    ----------
    folders
        The folders whose tests pytest should rewrite and cache, relative to the repository
        (none: ``examples``).

    Returns
    -------
    int
        0 when every step wrote what it could, else the first failed collection's exit code.
    """
    compileall.compile_dir(str(REPO / "pytest_pbs"), quiet=1)
    # Bytecode writing on; and no PBS_REQUIRE_ALL (make test's strict mode), under which the
    # LIBERO example's skip outside its venv would stop the collection.
    dropped = ("PYTHONDONTWRITEBYTECODE", "PBS_REQUIRE_ALL")
    env = {key: value for key, value in os.environ.items() if key not in dropped}
    path = [str(REPO / "scripts"), env.get("PYTHONPATH", "")]
    env["PYTHONPATH"] = os.pathsep.join(filter(None, path))
    worst = 0
    for index, folder in enumerate(folders or ["examples"]):
        # The same `python -m pytest` from the repository root as `make demo` and `make test`
        # run: which modules pytest rewrites depends on what is on sys.path (the editable
        # install's egg-info in the root lists the package's files).
        command = [sys.executable, "-m", "pytest", "--collect-only", "-qq"]
        command += ["-p", "no:cacheprovider", folder]
        if index == 0:  # the package's modules once; later folders would only read them back
            command += ["-p", "write_bytecode"]
        done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
        lines = [line for line in done.stdout.splitlines() if line.startswith("[bytecode]")]
        print(*lines, f"[bytecode] {folder}: collected", sep="\n")
        # 5: nothing collected. A failed collection shows again in the run itself.
        if done.returncode not in (0, 5):
            print(done.stdout[-3000:], done.stderr[-3000:], sep="\n", file=sys.stderr)
            print(f"[bytecode] {folder}: collection exited {done.returncode}", file=sys.stderr)
            worst = worst or done.returncode
    return worst


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
