"""What a LeRobot checkpoint folder must hold before anything of it is loaded.

A checkpoint is a ``save_pretrained`` directory: ``config.json`` with the policy ``type``,
``model.safetensors`` (an adapter folder: ``adapter_config.json`` instead), and the
``policy_preprocessor.json`` / ``policy_postprocessor.json`` pipelines with their
normalisation stats.

A pipeline file is code, as lerobot reads it: a step ``{"class": "module.Name", "config":
{...}}`` makes lerobot import ``module`` and call ``Name(**config)``, so a checkpoint could
name ``subprocess.Popen`` and run a command when it is loaded. :func:`review_pipeline_file`
allows registered processor steps only (``registry_name``: a name lerobot or an imported module
registered, looked up, never imported by name) and state files that are safetensors inside the
folder, and refuses anything else before lerobot sees the file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from pytest_pbs.errors import PbsInputError

__all__ = [
    "POSTPROCESSOR_FILE",
    "PREPROCESSOR_FILE",
    "checkpoint_dir",
    "checkpoint_type",
    "review_pipeline_file",
    "review_pipeline_files",
]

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


def _refuse(path: Path, where: str, problem: str) -> PbsInputError:
    return PbsInputError(
        f"{path}: {where} {problem}; pytest-pbs loads registered processor steps only "
        "(lerobot imports and calls any class a step names, so a checkpoint could run code "
        "when it is loaded). If the step is yours, register it with "
        '@ProcessorStepRegistry.register("name") in a module imported before loading, and '
        "save the pipeline again (its step then has a registry_name)"
    )


def _review_step(path: Path, index: int, step: object) -> None:
    where = f"step {index}"
    if not isinstance(step, dict):
        raise _refuse(path, where, f"is a {type(step).__name__}, not a map")
    name = step.get("registry_name")
    if not isinstance(name, str) or not name:
        named = step.get("class")
        shown = f"names the class {named!r}" if named is not None else "has no registry_name"
        raise _refuse(path, where, f"{shown} instead of a registered step's registry_name")
    where = f"step {index} ({name!r})"
    if not isinstance(step.get("config", {}), dict):
        raise _refuse(path, where, "has a config that is not a map")
    state = step.get("state_file")
    if state is None:
        return
    plain = isinstance(state, str) and Path(state).name == state and not state.startswith(".")
    if not plain or not state.endswith(".safetensors") or not (path.parent / state).is_file():
        raise PbsInputError(
            f"{path}: {where} names the state file {state!r}; a step's state must be a "
            ".safetensors file inside the checkpoint folder (no path, no other format)"
        )


def review_pipeline_file(path: Path) -> None:
    """Refuse a processor pipeline file that names anything but registered steps.

    Raises
    ------
    PbsInputError
        If the file is not a pipeline (a map with a list of ``steps``), or a step has no
        ``registry_name`` (a ``"class"`` to import instead), a config that is not a map, or a
        state file that is not a ``.safetensors`` file in the folder; the message names the
        file and the step.
    """
    try:
        pipeline = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise PbsInputError(f"{path} is not a readable processor pipeline ({exc})") from None
    steps = pipeline.get("steps") if isinstance(pipeline, dict) else None
    if not isinstance(steps, list):
        raise PbsInputError(f"{path} is not a processor pipeline: no list of 'steps'")
    for index, step in enumerate(steps):
        _review_step(path, index, step)


def review_pipeline_files(directory: str | os.PathLike[str]) -> None:
    """:func:`review_pipeline_file` on a checkpoint's pre- and post-processor files (those it
    has: a missing one is :func:`checkpoint_dir`'s error, or lerobot's)."""
    for name in (PREPROCESSOR_FILE, POSTPROCESSOR_FILE):
        path = Path(directory) / name
        if path.exists():
            review_pipeline_file(path)
