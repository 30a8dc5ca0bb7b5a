"""LeRobot policies: any ``PreTrainedPolicy`` checkpoint behind the runner's policy interface.

:func:`load_policy` loads a ``save_pretrained`` folder (or a LoRA adapter folder written by
``pytest-pbs finetune``) offline, on CPU by default, and returns a :class:`LeRobotPolicy`.

The rooms: :mod:`.adapter` (:class:`LeRobotPolicy`: numpy <-> torch, action chunks, batched
slots), :mod:`.loading` (checkpoint, processors, adapters), :mod:`.checkpoint` (what a folder
must hold), :mod:`.imports` (the import deferral that keeps a load to its own policy type).
"""

from __future__ import annotations

from pytest_pbs.policies.lerobot.adapter import LeRobotPolicy
from pytest_pbs.policies.lerobot.checkpoint import POSTPROCESSOR_FILE, PREPROCESSOR_FILE
from pytest_pbs.policies.lerobot.loading import (
    adapter_base_path,
    import_policy_class,
    load_adapter_for_inference,
    load_checkpoint,
    load_policy,
    read_policy_config,
)

__all__ = [
    "POSTPROCESSOR_FILE",
    "PREPROCESSOR_FILE",
    "LeRobotPolicy",
    "adapter_base_path",
    "import_policy_class",
    "load_adapter_for_inference",
    "load_checkpoint",
    "load_policy",
    "read_policy_config",
]
