"""The openpi wire format: msgpack with numpy arrays, never pickle.

Byte-compatible with ``openpi_client.msgpack_numpy`` (openpi-client 0.1.2), which is not a
dependency here (it pins numpy < 2). An array travels as the map
``{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": <dtype.str>, b"shape": [...]}`` and a
numpy scalar as ``{b"__npgeneric__": True, b"data": <item>, b"dtype": <dtype.str>}``; the keys
are msgpack *bin* strings, as openpi writes them (maps with text keys are read as well).
Object, void and complex dtypes are refused on both sides: nothing on the wire can name code.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

from pytest_pbs.errors import PbsMissingExtraError

__all__ = ["WireFormatError", "packb", "unpackb"]

_REFUSED_KINDS = ("V", "O", "c")


class WireFormatError(ValueError):
    """A message could not be encoded or decoded in the openpi wire format."""


def _msgpack() -> ModuleType:
    try:
        import msgpack
    except ModuleNotFoundError as exc:
        raise PbsMissingExtraError("msgpack", extra="remote") from exc
    return msgpack


def _encode(obj: object) -> dict[bytes, object]:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise WireFormatError(f"dtype {obj.dtype} cannot travel in the openpi format")
    if isinstance(obj, np.ndarray):
        array = np.ascontiguousarray(obj)
        return {
            b"__ndarray__": True,
            b"data": array.tobytes(),
            b"dtype": array.dtype.str,
            b"shape": list(array.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise WireFormatError(f"cannot encode {type(obj).__name__} in the openpi format")


def _field(obj: dict[Any, Any], name: str) -> Any:
    key = name.encode()
    return obj[key] if key in obj else obj[name]


def _decode(obj: dict[Any, Any]) -> object:
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        dtype = np.dtype(_field(obj, "dtype"))
        if dtype.kind in _REFUSED_KINDS:
            raise WireFormatError(f"refusing an array of dtype {dtype} from the wire")
        shape = tuple(int(n) for n in _field(obj, "shape"))
        data = _field(obj, "data")
        try:
            return np.frombuffer(data, dtype=dtype).reshape(shape)
        except ValueError as exc:
            raise WireFormatError(f"array of shape {shape} and dtype {dtype}: {exc}") from exc
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        dtype = np.dtype(_field(obj, "dtype"))
        if dtype.kind in _REFUSED_KINDS:
            raise WireFormatError(f"refusing a scalar of dtype {dtype} from the wire")
        return dtype.type(_field(obj, "data"))
    return obj


def packb(obj: object) -> bytes:
    """Encode ``obj`` (dicts, lists, str, numbers, numpy arrays and scalars) as openpi does.

    Raises
    ------
    WireFormatError
        For objects msgpack cannot carry (no pickle fallback) or refused dtypes.
    """
    msgpack = _msgpack()
    try:
        data: bytes = msgpack.packb(obj, default=_encode, use_bin_type=True)
    except TypeError as exc:
        raise WireFormatError(str(exc)) from exc
    return data


def unpackb(data: bytes) -> object:
    """Decode one openpi message (arrays come back read-only, sharing the message's buffer).

    Raises
    ------
    WireFormatError
        If ``data`` is not a valid message.
    """
    msgpack = _msgpack()
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False)
    except WireFormatError:
        raise
    except (ValueError, TypeError, KeyError, msgpack.ExtraData, msgpack.FormatError) as exc:
        raise WireFormatError(f"not an openpi message: {exc}") from exc
