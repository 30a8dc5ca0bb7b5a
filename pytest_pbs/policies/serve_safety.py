"""What ``pytest-pbs serve`` accepts from a client and what it tells one.

**Frames are bounded** by what an observation of the served policy needs: the policy's own
inputs (``input_shapes``, every value counted as 8 bytes) or openpi's LIBERO form (two
224 x 224 x 3 images), whichever is larger, times ``max_batch`` (a batched request holds that
many), twice over, plus 64 KiB for keys and the prompt (:func:`frame_limit`). A policy that
declares no inputs gets :data:`UNKNOWN_OBSERVATION_BYTES` per observation. A larger frame
closes the connection (websocket code 1009, "message too big") before it is read into memory.

**Clients learn what failed, not where**: an error reaches a client as one line, the exception's
type and message with every absolute path cut to its last component
(:func:`client_error`); the traceback stays in the server's log. The checkpoint's folder is
named by its last component only.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = [
    "UNKNOWN_OBSERVATION_BYTES",
    "client_error",
    "frame_limit",
    "observation_bytes",
    "public_name",
]

#: Bytes allowed per observation of a policy that declares no inputs.
UNKNOWN_OBSERVATION_BYTES = 8 * 2**20
#: openpi's LIBERO observation: agent view and wrist image, 224 x 224 x 3 ``uint8`` each.
LIBERO_OBSERVATION_BYTES = 2 * 224 * 224 * 3
_SLACK = 64 * 2**10

#: An absolute path (not part of a URL or of a relative key such as ``observation/image``).
_ABSOLUTE_PATH = re.compile(r"(?<![\w:/.~-])/(?:[^\s'\"/]+/)+")


def observation_bytes(input_shapes: Mapping[str, Sequence[int]] | None) -> int:
    """The largest encoded observation of a policy reading ``input_shapes``."""
    if not input_shapes:
        return UNKNOWN_OBSERVATION_BYTES
    own = sum(8 * math.prod(int(n) for n in shape) for shape in input_shapes.values())
    return max(own, LIBERO_OBSERVATION_BYTES)


def frame_limit(input_shapes: Mapping[str, Sequence[int]] | None, max_batch: int) -> int:
    """The default largest frame a server of this policy reads (see the module docstring)."""
    return 2 * max(1, int(max_batch)) * observation_bytes(input_shapes) + _SLACK


def client_error(exc: BaseException) -> str:
    """What a client is told of ``exc``: ``"Type: message"`` on one line, absolute paths cut
    to their last component, at most 2,000 characters."""
    text = " ".join(str(exc).split())
    text = _ABSOLUTE_PATH.sub(".../", text)
    line = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return line[:2000]


def public_name(spec: str) -> str:
    """How a served policy is named to clients: a checkpoint folder by its last component,
    ``MODULE:CALLABLE`` as given."""
    if ":" in spec and not Path(spec).exists() and not spec.startswith("lerobot:"):
        return spec
    path = spec[len("lerobot:") :] if spec.startswith("lerobot:") else spec
    return Path(path).expanduser().name or path
