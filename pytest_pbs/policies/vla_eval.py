"""The vla-eval harness's websocket protocol (vla-eval 0.8.0), client side.

One vla-eval model server serves many models behind one protocol. Frames are msgpack maps
``{"type", "payload", "seq", "timestamp"}`` (:mod:`.codecs`); the conversation, as
``vla_eval.connection.Connection`` and ``vla_eval.model_servers.serve`` hold it:

1. the client opens ``ws://host:port`` and sends ``hello`` (``harness_version``,
   ``protocol_version``); the server answers ``hello`` with its ``capabilities``,
   ``model_server`` and, where it declares them, ``observation_spec``, ``action_spec`` and
   ``observation_params``. That reply is this client's metadata;
2. ``episode_start`` (``{"task": {"name": <instruction>}}``) opens an episode (the server
   resets its model and its action-chunk buffer);
3. each ``observation`` (``{"images": {camera: H x W x 3 uint8}, "task_description", "states"}``)
   gets one ``action`` (``{"actions": action_dim floats}``) with the same ``seq``: the server
   keeps the chunk;
4. ``episode_end`` (``{"metrics": {"success"}, "steps", "error"}``) closes it;
5. a failure inside the server is an ``error`` frame (``{"error": "..."}``); the connection
   stays open, so that error is an error outcome of this rollout and the next one goes on.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pytest_pbs.errors import PbsMissingExtraError
from pytest_pbs.policies.base import EpisodeOutcome, Observation
from pytest_pbs.policies.codecs import VLA_EVAL_PROTOCOL_VERSION, pack_frame, unpack_frame
from pytest_pbs.policies.openpi_io import WireFormatError
from pytest_pbs.policies.transport import (
    ConnectionLost,
    RemotePolicyError,
    resize_with_pad,
    scene_image,
)

__all__ = ["VlaEvalObservationMapping", "VlaEvalTransport"]

#: LIBERO scene cameras and the names vla-eval's LIBERO benchmark sends them under.
LIBERO_CAMERAS = {"agentview": "agentview", "robot0_eye_in_hand": "wrist"}


def _version() -> str:
    try:
        return importlib.metadata.version("pytest-pbs")
    except importlib.metadata.PackageNotFoundError:
        return "0"


@dataclass(frozen=True)
class VlaEvalObservationMapping:
    """Scene observation -> a vla-eval observation payload.

    Attributes
    ----------
    cameras : dict of str to str or None
        Scene camera -> name under ``images``; ``None``: every camera of the observation,
        LIBERO's renamed as vla-eval's LIBERO benchmark names them (``agentview``, ``wrist``).
    mirror : bool or None
        Reverse image columns; ``None``: for LIBERO's cameras only (vla-eval's LIBERO benchmark
        sends robosuite's raw frame turned by 180 degrees, the upright image mirrored).
    size : int or None
        Resize (and pad) images to ``size x size``; ``None`` sends them as rendered.
    """

    cameras: Mapping[str, str] | None = None
    mirror: bool | None = None
    size: int | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __call__(self, observation: Observation) -> dict[str, Any]:
        """The payload of one ``observation`` frame."""
        if self.cameras is None:
            names = sorted(
                k[len("observation.images.") :]
                for k in observation
                if k.startswith("observation.images.")
            )
            cameras = {c: LIBERO_CAMERAS.get(c, c) for c in names}
        else:
            cameras = dict(self.cameras)
        images: dict[str, np.ndarray] = {}
        for camera, name in cameras.items():
            image = scene_image(observation, camera, required=True)
            assert image is not None  # required=True raises instead
            mirror = camera in LIBERO_CAMERAS if self.mirror is None else self.mirror
            if mirror:
                image = image[:, ::-1]
            if self.size is not None:
                image = resize_with_pad(image, self.size, self.size)
            images[name] = np.ascontiguousarray(image, dtype=np.uint8)
        payload: dict[str, Any] = {
            "images": images,
            "task_description": str(observation.get("task", "")),
            "states": np.asarray(observation["observation.state"], dtype=np.float32).reshape(-1),
        }
        payload.update(self.extra)
        return payload


class VlaEvalTransport:
    """One vla-eval websocket connection.

    Parameters
    ----------
    address
        ``ws://host:port`` of the model server.
    timeout
        Seconds to wait for the ``hello`` reply and for each action.
    """

    def __init__(self, address: str, timeout: float = 120.0) -> None:
        self.address = address
        self.timeout = float(timeout)
        self._conn: Any = None
        self._seq = 0
        self.metadata: dict[str, Any] = {}

    def _send(self, kind: str, payload: dict[str, Any]) -> int:
        from websockets.exceptions import ConnectionClosed

        if self._conn is None:
            raise ConnectionLost("not connected")
        self._seq += 1
        data = pack_frame(kind, payload, self._seq)
        try:
            self._conn.send(data)
        except (ConnectionClosed, OSError) as exc:
            self.close()
            raise ConnectionLost(f"connection closed: {exc}") from exc
        return self._seq

    def _recv(self, what: str) -> tuple[str, dict[str, Any], int]:
        from websockets.exceptions import ConnectionClosed

        try:
            data = self._conn.recv(timeout=self.timeout)
        except TimeoutError:
            self.close()
            raise RemotePolicyError(
                f"vla-eval server at {self.address} sent no {what} within {self.timeout:g} s"
            ) from None
        except (ConnectionClosed, OSError) as exc:
            self.close()
            raise ConnectionLost(f"connection closed: {exc}") from exc
        if isinstance(data, str):
            raise RemotePolicyError(
                f"vla-eval server at {self.address} sent a text frame ({data[:200]!r}); "
                "vla-eval frames are binary msgpack"
            )
        try:
            return unpack_frame(data)
        except WireFormatError as exc:
            raise RemotePolicyError(f"vla-eval server at {self.address}: {exc}") from exc

    def open(self) -> dict[str, Any]:
        """Connect and exchange ``hello`` frames; the server's reply is the metadata."""
        try:
            from websockets.exceptions import InvalidHandshake, InvalidURI
            from websockets.sync.client import connect
        except ModuleNotFoundError as exc:
            raise PbsMissingExtraError("websockets", extra="remote") from exc
        try:
            self._conn = connect(
                self.address,
                compression=None,
                max_size=None,
                open_timeout=self.timeout,
                ping_interval=None,
            ).__enter__()
        except (InvalidHandshake, InvalidURI) as exc:
            raise RemotePolicyError(
                f"vla-eval server at {self.address} refused the websocket handshake: {exc}"
            ) from exc
        except OSError as exc:
            raise ConnectionLost(str(exc) or type(exc).__name__) from exc
        self._seq = 0
        try:
            self._send(
                "hello",
                {
                    "harness_version": f"pytest-pbs {_version()}",
                    "protocol_version": VLA_EVAL_PROTOCOL_VERSION,
                },
            )
            kind, payload, _ = self._recv("hello reply")
        except ConnectionLost as exc:
            raise RemotePolicyError(
                f"vla-eval server at {self.address} closed the connection during the hello "
                f"handshake: {exc}"
            ) from exc
        if kind != "hello":
            self.close()
            detail = payload.get("error", payload) if kind == "error" else kind
            raise RemotePolicyError(
                f"vla-eval server at {self.address} answered hello with {kind!r}: {detail}"
            )
        version = payload.get("protocol_version")
        if version is not None and version != VLA_EVAL_PROTOCOL_VERSION:
            self.close()
            raise RemotePolicyError(
                f"vla-eval server at {self.address} speaks protocol version {version}, this "
                f"client {VLA_EVAL_PROTOCOL_VERSION}"
            )
        self.metadata = payload
        return payload

    def start_episode(self, task: str) -> None:
        """Send ``episode_start``."""
        self._send("episode_start", {"task": {"name": task}})

    def request(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        """Send one ``observation`` frame, return the ``action`` payload of the same seq."""
        seq = self._send("observation", dict(observation))
        while True:
            kind, payload, answer_seq = self._recv("action")
            if kind == "error":
                message = payload.get("error", payload)
                raise RemotePolicyError(
                    f"error in the vla-eval server at {self.address}: {message}"
                )
            if kind == "action" and answer_seq == seq:
                return payload
            if kind == "action" and answer_seq < seq:
                continue  # a late answer to an earlier observation: skip it
            raise RemotePolicyError(
                f"vla-eval server at {self.address} answered observation {seq} with {kind!r} "
                f"(seq {answer_seq})"
            )

    def end_episode(self, outcome: EpisodeOutcome) -> None:
        """Send ``episode_end`` with the outcome."""
        self._send(
            "episode_end",
            {
                "metrics": {"success": bool(outcome.success)},
                "steps": int(outcome.steps),
                "error": outcome.error,
            },
        )

    def close(self) -> None:
        """Close the websocket."""
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None
