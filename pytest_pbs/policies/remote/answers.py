"""What a server's answer must hold, checked: an ``H x action_dim`` chunk of numbers, and (where
it reports one) a numeric inference time. Anything else is a :class:`RemoteProtocolError`
naming the server and the field, so one malformed answer fails its own slot only."""

from __future__ import annotations

from collections.abc import Mapping
from numbers import Real

import numpy as np

from pytest_pbs.policies.remote.transport import RemoteProtocolError

__all__ = ["action_chunk", "server_seconds"]


def action_chunk(
    response: Mapping[str, object], server: str, action_dim: int | None, hint: str = ""
) -> np.ndarray:
    """The answer's ``actions`` as a ``float64`` ``H x D`` array (one action: ``1 x D``).

    Parameters
    ----------
    response
        The answer map.
    server
        How messages name the server.
    action_dim
        The action length the scene takes (``None``: any).
    hint
        Added to the message of a wrong action length.

    Raises
    ------
    RemoteProtocolError
        If ``actions`` is missing, not numbers, not 1- or 2-d, empty, or of another length.
    """
    if "actions" not in response:
        raise RemoteProtocolError(
            f"{server} answered without 'actions' (keys: {sorted(map(str, response))})"
        )
    try:
        chunk = np.asarray(response["actions"], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RemoteProtocolError(
            f"{server} answered 'actions' that are not numbers "
            f"({type(response['actions']).__name__}: {exc})"
        ) from exc
    if chunk.ndim == 1:
        chunk = chunk[None, :]
    if chunk.ndim != 2 or chunk.shape[0] == 0 or chunk.shape[1] == 0:
        raise RemoteProtocolError(
            f"{server}: expected an H x action_dim chunk, got shape {chunk.shape}"
        )
    if action_dim is not None and chunk.shape[1] != action_dim:
        raise RemoteProtocolError(
            f"{server} answered {chunk.shape[1]}-d actions, the scene takes {action_dim}-d "
            f"ones{hint} (check the served model, or pass action_dim=None and an "
            "action_transform that selects the dimensions)"
        )
    return chunk


def server_seconds(response: Mapping[str, object], server: str) -> float:
    """The inference time the server reported (openpi's ``server_timing.infer_ms``), in
    seconds; 0 where it reported none.

    Raises
    ------
    RemoteProtocolError
        If ``server_timing`` is there but its ``infer_ms`` is not a number.
    """
    timing = response.get("server_timing")
    if timing is None:
        return 0.0
    infer_ms = timing.get("infer_ms") if isinstance(timing, Mapping) else timing
    if infer_ms is None:
        return 0.0
    if isinstance(infer_ms, bool) or not isinstance(infer_ms, Real):
        raise RemoteProtocolError(
            f"{server} answered server_timing {timing!r}: infer_ms is not a number"
        )
    return float(infer_ms) / 1000.0
