"""Wire codecs of the vla-eval and OpenVLA-OFT protocols (openpi's is :mod:`.openpi_io`).

**vla-eval** (vla-eval 0.8.0, ``vla_eval.protocol``): every websocket frame is one msgpack map
``{"type", "payload", "seq", "timestamp"}``; inside it a numpy array is the text-key map
``{"__ndarray__": True, "data": <raw bytes>, "dtype": <dtype.str>, "shape": [...]}`` (bool,
int, uint and float only) and an ``H x W x C`` ``uint8`` image with 1, 3 or 4 channels is
``{"__image__": True, "format": "png", "data": <PNG bytes>, "shape": [...]}`` (``"raw"``
images carry ``dtype`` and raw bytes instead). Numpy scalars travel as plain numbers.

**OpenVLA-OFT** (``vla-scripts/deploy.py``, a FastAPI app with ``json_numpy.patch()``): the
JSON body of ``POST /act`` and its answer carry arrays in ``json-numpy``'s encoding
``{"__numpy__": <base64 of the raw bytes>, "dtype": <numpy descr>, "shape": [...]}``. The
``json-numpy`` package (one small MIT module) is used for it; object, void and complex dtypes
are refused on decoding, as in :mod:`.openpi_io`.
"""

from __future__ import annotations

import io
import time
from types import ModuleType
from typing import Any

import numpy as np

from pytest_pbs.errors import PbsMissingExtraError
from pytest_pbs.policies.remote.openpi_wire import WireFormatError

__all__ = [
    "VLA_EVAL_PROTOCOL_VERSION",
    "json_dumps",
    "json_loads",
    "pack_frame",
    "unpack_frame",
]

#: The vla-eval protocol version this client speaks (``vla_eval.protocol.PROTOCOL_VERSION``).
VLA_EVAL_PROTOCOL_VERSION = 1
#: vla-eval's frame types.
FRAME_TYPES = ("hello", "observation", "action", "episode_start", "episode_end", "error")

_ALLOWED_KINDS = frozenset("biuf")


def _msgpack() -> ModuleType:
    try:
        import msgpack
    except ModuleNotFoundError as exc:
        raise PbsMissingExtraError("msgpack", extra="remote") from exc
    return msgpack


def _json_numpy() -> ModuleType:
    try:
        import json_numpy  # type: ignore[import-untyped]
    except ModuleNotFoundError as exc:
        raise PbsMissingExtraError("json-numpy", extra="remote") from exc
    return json_numpy


# ---------------------------------------------------------------------- vla-eval
def _is_image(array: np.ndarray) -> bool:
    return array.ndim == 3 and array.dtype == np.uint8 and array.shape[2] in (1, 3, 4)


def _encode_png(image: np.ndarray) -> bytes:
    from PIL import Image

    pixels = image[:, :, 0] if image.shape[2] == 1 else image
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels)).save(buffer, format="PNG")
    return buffer.getvalue()


def _decode_png(data: bytes, shape: Any) -> np.ndarray:
    from PIL import Image

    try:
        image = np.array(Image.open(io.BytesIO(data)))
    except Exception as exc:
        raise WireFormatError(f"an __image__ field is not a readable image: {exc}") from exc
    if image.ndim == 2:
        image = image[:, :, None]
    if shape is not None and tuple(image.shape) != tuple(int(n) for n in shape):
        raise WireFormatError(f"image decodes to shape {image.shape}, its header says {shape}")
    return image


def _vla_encode(obj: object) -> dict[str, object] | bool | int | float:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _ALLOWED_KINDS:
            raise WireFormatError(f"dtype {obj.dtype} cannot travel in vla-eval frames")
        if _is_image(obj):
            return {
                "__image__": True,
                "format": "png",
                "data": _encode_png(obj),
                "shape": list(obj.shape),
            }
        array = np.ascontiguousarray(obj)
        return {
            "__ndarray__": True,
            "data": array.tobytes(),
            "dtype": array.dtype.str,
            "shape": list(array.shape),
        }
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    raise WireFormatError(f"cannot encode {type(obj).__name__} in a vla-eval frame")


def _vla_decode(obj: dict[Any, Any]) -> object:
    if "__image__" in obj:
        if obj.get("format", "raw") == "raw":
            return _array(obj)
        return _decode_png(obj["data"], obj.get("shape"))
    if "__ndarray__" in obj:
        return _array(obj)
    return obj


def _array(obj: dict[Any, Any]) -> np.ndarray:
    dtype = np.dtype(obj["dtype"])
    if dtype.kind not in _ALLOWED_KINDS:
        raise WireFormatError(f"refusing an array of dtype {dtype} from the wire")
    shape = tuple(int(n) for n in obj["shape"])
    try:
        return np.frombuffer(obj["data"], dtype=dtype).reshape(shape).copy()
    except ValueError as exc:
        raise WireFormatError(f"array of shape {shape} and dtype {dtype}: {exc}") from exc


def pack_frame(kind: str, payload: dict[str, object], seq: int) -> bytes:
    """One vla-eval frame ``{"type", "payload", "seq", "timestamp"}`` as msgpack bytes.

    Raises
    ------
    WireFormatError
        For an unknown frame type or a value the protocol cannot carry.
    """
    if kind not in FRAME_TYPES:
        raise WireFormatError(f"unknown vla-eval frame type {kind!r} (known: {FRAME_TYPES})")
    frame = {"type": kind, "payload": payload, "seq": int(seq), "timestamp": time.time()}
    try:
        data: bytes = _msgpack().packb(frame, default=_vla_encode, use_bin_type=True)
    except TypeError as exc:
        raise WireFormatError(str(exc)) from exc
    return data


def unpack_frame(data: bytes) -> tuple[str, dict[str, object], int]:
    """``(type, payload, seq)`` of one vla-eval frame.

    Raises
    ------
    WireFormatError
        If ``data`` is not a vla-eval frame (fields missing, unknown type, refused dtype).
    """
    msgpack = _msgpack()
    try:
        raw = msgpack.unpackb(data, object_hook=_vla_decode, raw=False)
    except WireFormatError:
        raise
    except (ValueError, TypeError, KeyError, msgpack.ExtraData, msgpack.FormatError) as exc:
        raise WireFormatError(f"not a vla-eval frame: {exc}") from exc
    if not isinstance(raw, dict):
        raise WireFormatError(f"a vla-eval frame is a map, got {type(raw).__name__}")
    missing = [k for k in ("type", "payload", "seq", "timestamp") if k not in raw]
    if missing:
        raise WireFormatError(f"vla-eval frame without {missing} (keys: {sorted(map(str, raw))})")
    if raw["type"] not in FRAME_TYPES:
        raise WireFormatError(f"unknown vla-eval frame type {raw['type']!r}")
    seq = raw["seq"]
    if isinstance(seq, bool) or not isinstance(seq, int):
        raise WireFormatError(f"a vla-eval frame's seq is an integer, got {seq!r}")
    payload = raw["payload"] if isinstance(raw["payload"], dict) else {"value": raw["payload"]}
    return str(raw["type"]), payload, seq


# ---------------------------------------------------------------------- json-numpy (OFT)
def _refuse_unsafe(obj: dict[str, object]) -> dict[str, object]:
    if "__numpy__" in obj:
        dtype = obj.get("dtype")
        try:
            kind = np.lib.format.descr_to_dtype(dtype).kind  # type: ignore[no-untyped-call]
        except (TypeError, ValueError) as exc:
            raise WireFormatError(f"json-numpy array with unreadable dtype {dtype!r}") from exc
        if kind in ("O", "V", "c"):
            raise WireFormatError(f"refusing a json-numpy array of dtype {dtype!r}")
    return obj


def json_dumps(obj: object) -> str:
    """JSON text with numpy arrays in json-numpy's encoding (what OFT's server reads)."""
    try:
        text: str = _json_numpy().dumps(obj)
    except TypeError as exc:
        raise WireFormatError(str(exc)) from exc
    return text


def json_loads(text: str | bytes) -> object:
    """Decode json-numpy JSON (arrays come back read-only).

    Raises
    ------
    WireFormatError
        If ``text`` is not JSON or holds a refused dtype.
    """
    try:
        return _json_numpy().loads(text, object_hook=_refuse_unsafe)
    except WireFormatError:
        raise
    except (ValueError, TypeError, KeyError) as exc:
        raise WireFormatError(f"not json-numpy JSON: {exc}") from exc
