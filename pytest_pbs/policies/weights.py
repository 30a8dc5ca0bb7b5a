"""Which weight files a policy may load: safetensors only, unless pickle is explicitly allowed.

A ``.bin`` / ``.pt`` / ``.pth`` / ``.ckpt`` file is a Python pickle: loading it (``torch.load``)
can run any code its author put in it. safetensors files hold tensors only. A checkpoint or
adapter folder whose weights exist only as pickle files is therefore refused, unless the user
says they trust it (``load_policy(..., allow_pickle=True)``, ``--pbs-allow-pickle``, or the
environment variable :data:`ALLOW_PICKLE_ENV` set to ``1``, which the plugin sets for its
workers).
"""

from __future__ import annotations

import os
from pathlib import Path

from pytest_pbs.errors import PbsInputError

__all__ = [
    "ALLOW_PICKLE_ENV",
    "PICKLE_SUFFIXES",
    "WEIGHT_FILES",
    "check_weight_files",
    "pickle_allowed",
]

#: Environment variable that allows pickle-based weights (``1``); ``--pbs-allow-pickle`` sets it.
ALLOW_PICKLE_ENV = "PYTEST_PBS_ALLOW_PICKLE"
#: The safetensors weight files of a checkpoint and of a LoRA adapter folder.
WEIGHT_FILES = ("model.safetensors", "adapter_model.safetensors")
#: Suffixes of pickle-based weight files.
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")


def pickle_allowed(allow_pickle: bool | None = None) -> bool:
    """``allow_pickle`` if given, else whether :data:`ALLOW_PICKLE_ENV` is ``1``."""
    if allow_pickle is not None:
        return bool(allow_pickle)
    return os.environ.get(ALLOW_PICKLE_ENV, "") == "1"


def check_weight_files(directory: Path, allow_pickle: bool | None = None) -> None:
    """Refuse a checkpoint or adapter folder whose weights are pickle files only.

    Parameters
    ----------
    directory
        The checkpoint (``model.safetensors``) or LoRA adapter (``adapter_model.safetensors``)
        folder.
    allow_pickle
        Allow pickle-based weights (default: :data:`ALLOW_PICKLE_ENV`).

    Raises
    ------
    PbsInputError
        Naming the pickle file(s), why they are refused and how to allow them.
    """
    if not directory.is_dir() or pickle_allowed(allow_pickle):
        return
    # the weights' own file: another .safetensors (a processor's state) does not count, or an
    # adapter folder with adapter_model.bin and a copy of the processors would pass
    if any((directory / name).is_file() for name in WEIGHT_FILES):
        return
    pickles = sorted(
        p.name for p in directory.iterdir() if p.is_file() and p.suffix in PICKLE_SUFFIXES
    )
    if pickles:
        raise PbsInputError(
            f"policy folder {str(directory)!r} has weights only as pickle file(s) "
            f"{', '.join(pickles)}: loading a pickle can run arbitrary code, so pytest-pbs loads "
            "safetensors only; convert the weights to .safetensors, or, for a checkpoint you "
            "trust, pass allow_pickle=True to load_policy (--pbs-allow-pickle in pytest)"
        )
