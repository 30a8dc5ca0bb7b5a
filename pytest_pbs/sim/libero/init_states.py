"""LIBERO's official init states (``.pruned_init`` files), read without torch."""

from __future__ import annotations

import codecs
import io
import os
import pickle
import zipfile
from typing import Any

import numpy as np

from pytest_pbs.errors import PbsInputError

__all__ = ["load_init_states"]


class _InitStateUnpickler(pickle.Unpickler):
    """Reads LIBERO's ``.pruned_init`` files (a ``torch.save`` of one numpy array) without torch.

    Only numpy's array reconstruction is allowed; anything else in the file is refused.
    """

    _ALLOWED = frozenset(
        {
            ("numpy.core.multiarray", "_reconstruct"),
            ("numpy._core.multiarray", "_reconstruct"),
            ("numpy", "ndarray"),
            ("numpy", "dtype"),
            ("_codecs", "encode"),
        }
    )

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in self._ALLOWED:
            raise pickle.UnpicklingError(f"init-state file refers to {module}.{name}: refused")
        if name == "_reconstruct":
            return np._core.multiarray._reconstruct  # type: ignore[attr-defined]
        if name == "encode":
            return codecs.encode
        return getattr(np, name)

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError("init-state file holds torch tensors, not a numpy array")


def load_init_states(path: str | os.PathLike[str]) -> np.ndarray:
    """The init states of one LIBERO task, ``(n_states, state_dim)`` ``float64``, without torch.

    Parameters
    ----------
    path
        A LIBERO ``.pruned_init`` file.
    """
    with zipfile.ZipFile(path) as archive:
        names = [n for n in archive.namelist() if n.endswith("data.pkl")]
        if not names:
            raise PbsInputError(f"{path} is not a LIBERO init-state file (no data.pkl)")
        data = archive.read(names[0])
    states = _InitStateUnpickler(io.BytesIO(data)).load()
    array = np.asarray(states, dtype=np.float64)
    if array.ndim != 2:
        raise PbsInputError(f"{path}: expected a 2-D array of states, got shape {array.shape}")
    return array
