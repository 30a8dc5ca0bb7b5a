"""Moved to :mod:`pytest_pbs.policies.lerobot` (kept importable for one release).

``pytest_pbs.policies.lerobot_policy`` is the package :mod:`pytest_pbs.policies.lerobot`
itself (the same module object), so its names, ``isinstance`` checks and patching behave as
before. Import the new path.
"""

from __future__ import annotations

import sys

from pytest_pbs.policies import lerobot as _new
from pytest_pbs.policies.lerobot import *  # noqa: F403 (what mypy sees of the old path)
from pytest_pbs.policies.lerobot import __all__ as __all__

sys.modules[__name__] = _new
