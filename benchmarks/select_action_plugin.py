"""Measurement plugin: roll a LeRobot DiffusionPolicy out through lerobot's own ``select_action``.

lerobot 0.4.4's ``DiffusionPolicy.predict_action_chunk`` reads the observation history that
``select_action`` keeps in the policy (``populate_queues``); called directly, as
``LeRobotPolicy`` does for chunking policies, it stacks empty queues (``RuntimeError: stack
expects a non-empty TensorList``) and every rollout ends in an error. Until the adapter drives
such policies itself, this plugin makes ``LeRobotPolicy`` hand a diffusion policy one observation
per step to lerobot's ``select_action`` (which runs the network when its own action queue is
empty, every ``n_action_steps``) and run one episode at a time. It also seeds torch once when
the policy is built, so that a ``-n 0`` run draws the same noise every time; per-rollout seeding
is not there (the plugin's own seeding of sampling policies is what replaces this).

Usage (from the repository root)::

    PYTHONPATH=$PWD:$PWD/benchmarks pytest examples/ -p select_action_plugin -n 0 \\
        --pbs-policy=examples/checkpoints/diffusion_tabletop --pbs-grid=7 --pbs-k=4
"""

from __future__ import annotations

from typing import Any

#: Policy types whose ``predict_action_chunk`` needs ``select_action``'s observation queues.
QUEUE_FED_TYPES = frozenset({"diffusion"})
#: torch's global seed set when such a policy is built.
TORCH_SEED = 0


def use_lerobot_select_action() -> None:
    """Patch ``LeRobotPolicy`` so that queue-fed policy types go through ``select_action``."""
    from pytest_pbs.policies import lerobot_policy

    cls = lerobot_policy.LeRobotPolicy
    if getattr(cls, "_select_action_patched", False):
        return
    original = cls.__init__

    def __init__(self: Any, policy: Any, *args: Any, **kwargs: Any) -> None:
        original(self, policy, *args, **kwargs)
        if getattr(policy.config, "type", "") in QUEUE_FED_TYPES:
            self._chunked = False
            self._n_action_steps = 1
            self._batchable = False
            self.max_slots = 1
            self.sync_period = 1
            self._torch.manual_seed(TORCH_SEED)

    cls.__init__ = __init__  # type: ignore[method-assign]
    cls._select_action_patched = True  # type: ignore[attr-defined]


def pytest_configure(config: Any) -> None:
    """Apply the patch in every pytest process (controller and workers)."""
    use_lerobot_select_action()
