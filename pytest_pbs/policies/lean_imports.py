"""Moved to :mod:`pytest_pbs.policies.lerobot.imports` (kept importable for one release).

``pytest_pbs.policies.lean_imports`` is that module itself (the same module object), so
``OFF_PATH`` and the rest behave as before. Import the new path.
"""

from __future__ import annotations

import sys

from pytest_pbs.policies.lerobot import imports as _new
from pytest_pbs.policies.lerobot.imports import *  # noqa: F403 (what mypy sees of the old path)
from pytest_pbs.policies.lerobot.imports import __all__ as __all__

sys.modules[__name__] = _new
