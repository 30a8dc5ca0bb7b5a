"""Rendering with MuJoCo's EGL backend, then importing torch's triton, must not crash."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.sim

SCRIPT = """
from pytest_pbs.sim import load_scene
scene = load_scene("tabletop", image_size=32)
scene.reset(None, 0)
import torchvision.ops  # imports triton: segfaulted here before the preload
print("survived")
"""


def test_rendering_then_importing_torchvision_ops_survives() -> None:
    pytest.importorskip("torchvision")
    env = {**os.environ, "MUJOCO_GL": "egl"}
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "survived" in done.stdout
