"""Fixtures of the fault-injection suite: one uninterrupted reference run per worker."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def fault_work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder shared by the fault scenarios of this process (the baselines are run once)."""
    return tmp_path_factory.mktemp("faults")
