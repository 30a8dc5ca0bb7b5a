"""Settings of the LIBERO example, and a LIBERO-shaped stand-in policy for CPU runs.

The stand-in has openpi's interface, no learning, no GPU.

It is *not* a LIBERO policy: it reads only the 8-d state openpi's LIBERO clients send and
answers 10-step chunks of 7-d OSC deltas that lower the open gripper towards a point above
the table centre. It never accomplishes a LIBERO task; it exists so that the whole path
(scene, openpi observation mapping, websocket, chunks, plugin) runs here. On a GPU machine
the same test talks to a pi0 / pi0.5 openpi server instead (see README.md).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

#: Where the gripper is driven (world frame, metres): 10 cm above the table centre.
TARGET = np.array([0.0, 0.1, 1.0])
CHUNK = 10


class ReachDownPolicy:
    """openpi-style ``infer``: ``{"actions": 10 x 7}`` from ``observation/state``."""

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """One chunk of position deltas towards :data:`TARGET`, gripper open."""
        eef = np.asarray(obs["observation/state"], dtype=np.float64)[:3]
        step = np.clip((TARGET - eef) * 5.0, -1.0, 1.0)
        actions = np.zeros((CHUNK, 7))
        actions[:, :3] = step
        actions[:, 6] = -1.0
        return {"actions": actions}


def settings() -> dict[str, Any]:
    """The scene settings, from the ``PBS_LIBERO_*`` environment variables."""
    env = os.environ
    cameras = tuple(c for c in env.get("PBS_LIBERO_CAMERAS", "agentview").split(",") if c)
    return {
        "suite": env.get("PBS_LIBERO_SUITE", "libero_spatial"),
        "task_id": int(env.get("PBS_LIBERO_TASK", "0")),
        "distractor": env.get("PBS_LIBERO_DISTRACTOR") or None,
        "horizon": int(env.get("PBS_LIBERO_HORIZON", "220")),
        "image_size": int(env.get("PBS_LIBERO_IMAGE_SIZE", "64")),
        "cameras": cameras,
    }
