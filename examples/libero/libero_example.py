"""Settings of the LIBERO example, how it opens a checkpoint, and a LIBERO-shaped stand-in
policy for CPU runs.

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

#: How far (metres, along x and y) each episode moves the bowl to pick from its usual place:
#: the bundled policy's demonstrations and its PBS test use the same (``PBS_LIBERO_PICK_JITTER``).
PICK_JITTER = (0.03, 0.06)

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
    # The demonstrations' jitter by default: the PBS test runs the scene the policy was trained on.
    jitter = env.get("PBS_LIBERO_PICK_JITTER", ",".join(map(str, PICK_JITTER)))
    return {
        "suite": env.get("PBS_LIBERO_SUITE", "libero_spatial"),
        "task_id": int(env.get("PBS_LIBERO_TASK", "0")),
        "distractor": env.get("PBS_LIBERO_DISTRACTOR") or None,
        "horizon": int(env.get("PBS_LIBERO_HORIZON", "220")),
        "image_size": int(env.get("PBS_LIBERO_IMAGE_SIZE", "64")),
        "cameras": cameras,
        "pick_jitter": tuple(float(v) for v in jitter.split(",")),
    }


def open_exact(spec: str, **kwargs: Any) -> Any:
    """``open_policy(spec, **kwargs)``, with one forward pass per rollout for a checkpoint.

    A batched forward pass (``--pbs-batch``) differs from single ones in the last bits, and
    LIBERO's contact physics turns that into another rollout; with ``exact_batches`` a
    rollout's outcome and step count are the same whichever rollouts share a call.
    """
    from pytest_pbs.policies import open_policy

    policy = open_policy(spec, **kwargs)
    if hasattr(policy, "exact_batches"):
        policy.exact_batches = True
    return policy
