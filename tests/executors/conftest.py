"""Ray on this machine: loopback only, session files under pytest's temporary folder, and
nothing in the home folder."""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from pathlib import Path

import pytest

from pytest_pbs.run.executors.ray_executor import LOOPBACK_ENV


@pytest.fixture
def ray_env(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> Iterator[Path]:
    """``RAY_TMPDIR`` under pytest's base temp (short: Ray's socket paths are length-limited),
    loopback addresses, no inherited ``RAY_ADDRESS``, and the local clusters' token in
    ``RAY_AUTH_TOKEN`` (without it, ``ray.init`` writes one to ``~/.ray/auth_token``)."""
    base = tmp_path_factory.getbasetemp()
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is not None:  # the run's own root, not the longer per-worker one
        base = base.parent
    folder = base / f"r{(worker or '').removeprefix('gw')}"
    folder.mkdir(exist_ok=True)
    monkeypatch.setenv("RAY_TMPDIR", str(folder))
    monkeypatch.setenv(LOOPBACK_ENV, "0")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    if not os.environ.get("RAY_AUTH_TOKEN"):
        monkeypatch.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
    monkeypatch.setenv(
        "PYTHONPATH",
        os.pathsep.join(filter(None, [str(Path.cwd()), os.environ.get("PYTHONPATH", "")])),
    )
    yield folder
