"""What a LeRobot checkpoint folder must hold before anything of it is loaded.

A checkpoint is a ``save_pretrained`` directory: ``config.json`` with the policy ``type``,
``model.safetensors`` (an adapter folder: ``adapter_config.json`` instead), and the
``policy_preprocessor.json`` / ``policy_postprocessor.json`` pipelines with their
normalisation stats.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from pytest_pbs.errors import PbsInputError

__all__ = ["POSTPROCESSOR_FILE", "PREPROCESSOR_FILE", "checkpoint_dir", "checkpoint_type"]

PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"


def checkpoint_type(path: str | os.PathLike[str]) -> str:
    """The policy ``type`` a checkpoint's ``config.json`` names ("" where it names none)."""
    try:
        kind = json.loads((Path(path) / "config.json").read_text()).get("type")
    except (OSError, ValueError, AttributeError):
        return ""
    return kind if isinstance(kind, str) else ""


def checkpoint_dir(path: str | os.PathLike[str]) -> Path:
    """``path`` as a checkpoint folder, checked.

    Raises
    ------
    PbsInputError
        If it is not a folder, or lacks ``config.json`` (with a ``type``), the weights or the
        processor pipelines.
    """
    p = Path(path).expanduser()
    if not p.exists():
        raise PbsInputError(f"policy checkpoint {str(p)!r} does not exist")
    if not p.is_dir():
        raise PbsInputError(
            f"policy checkpoint {str(p)!r} is not a directory; expected a LeRobot "
            "save_pretrained folder (config.json, model.safetensors, policy_preprocessor.json)"
        )
    config = p / "config.json"
    if not config.is_file():
        raise PbsInputError(
            f"{str(p)!r} is not a LeRobot checkpoint: it has no config.json "
            "(expected a save_pretrained folder: config.json, model.safetensors, "
            "policy_preprocessor.json, policy_postprocessor.json)"
        )
    try:
        kind = json.loads(config.read_text()).get("type")
    except (OSError, ValueError, AttributeError) as exc:
        raise PbsInputError(f"{config} is not a readable LeRobot config ({exc})") from None
    if not isinstance(kind, str):
        raise PbsInputError(
            f"{config} is not a LeRobot policy config: it has no 'type' (e.g. \"act\")"
        )
    adapter = (p / "adapter_config.json").is_file()
    if not adapter and not (p / "model.safetensors").is_file():
        raise PbsInputError(f"LeRobot checkpoint {str(p)!r} has no model.safetensors")
    missing = [f for f in (PREPROCESSOR_FILE, POSTPROCESSOR_FILE) if not (p / f).is_file()]
    if missing:
        raise PbsInputError(
            f"LeRobot checkpoint {str(p)!r} has no {' / '.join(missing)}: pytest-pbs needs the "
            "policy's pre/post-processors (saved by lerobot >= 0.4 training) to normalise "
            "observations and actions as in training"
        )
    return p
