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

``episode_start``'s payload is a free-form episode config (vla-eval's runners send the task
there); this client adds the rollout's ``"seed"`` beside ``"task"``, for a model server that
samples to seed its episode with (vla-eval's own servers do not read it). A connection that
breaks mid-episode is reopened and the episode started again with ``episode_start`` (the
server's episode state went with the old connection).
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from pytest_pbs.policies.base import EpisodeOutcome, Observation
from pytest_pbs.policies.remote.codecs import (
    VLA_EVAL_PROTOCOL_VERSION,
    pack_frame,
    unpack_frame,
)
from pytest_pbs.policies.remote.openpi_wire import WireFormatError
from pytest_pbs.policies.remote.receive import (
    DEFAULT_MAX_FRAME_BYTES,
    Deadline,
    receive,
    websocket_connect,
    websocket_frame,
)
from pytest_pbs.policies.remote.transport import (
    ConnectionLost,
    RemotePolicyError,
    RemoteProtocolError,
    resize_with_pad,
    scene_image,
)

if TYPE_CHECKING:  # pragma: no cover
    from websockets.sync.client import ClientConnection

__all__ = ["ServerErrorFrame", "VlaEvalObservationMapping", "VlaEvalTransport"]

_R = TypeVar("_R")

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
    extra: Mapping[str, object] = field(default_factory=dict)

    def __call__(self, observation: Observation) -> dict[str, object]:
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
        payload: dict[str, object] = {
            "images": images,
            "task_description": str(observation.get("task", "")),
            "states": np.asarray(observation["observation.state"], dtype=np.float32).reshape(-1),
        }
        payload.update(self.extra)
        return payload


class ServerErrorFrame(RemotePolicyError):
    """The server answered with an ``error`` frame (its connection stays open)."""


class VlaEvalTransport:
    """One vla-eval websocket connection.

    Parameters
    ----------
    address
        ``ws://host:port`` of the model server.
    max_frame_bytes
        The largest frame read from the server.
    """

    def __init__(self, address: str, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES) -> None:
        self.address = address
        self.max_frame_bytes = int(max_frame_bytes)
        self._conn: ClientConnection | None = None
        self._seq = 0
        self.metadata: dict[str, object] = {}

    @property
    def connected(self) -> bool:
        """Whether a connection is open."""
        return self._conn is not None

    def _send(self, kind: str, payload: dict[str, object]) -> int:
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

    def _frame(self, deadline: Deadline) -> tuple[str, dict[str, object], int]:
        """The next frame, decoded (a text or unreadable frame is out of protocol)."""
        data = websocket_frame(self._conn, deadline, "frame")
        if isinstance(data, str):
            raise RemoteProtocolError(
                f"vla-eval server at {self.address} sent a text frame ({data[:200]!r}); "
                "vla-eval frames are binary msgpack"
            )
        try:
            return unpack_frame(data)
        except WireFormatError as exc:
            raise RemoteProtocolError(f"vla-eval server at {self.address}: {exc}") from exc

    def _receive(
        self,
        deadline: Deadline,
        what: str,
        accept: Callable[[tuple[str, dict[str, object], int]], _R | None],
    ) -> _R:
        """:func:`receive` on this connection; closed after anything but an ``error`` frame
        (the stream's state is unknown then: the next request reconnects)."""
        try:
            return receive(self._frame, deadline, what, accept)
        except ServerErrorFrame:
            raise
        except (ConnectionLost, RemotePolicyError):
            self.close()
            raise

    def open(self, deadline: Deadline) -> dict[str, object]:
        """Connect and exchange ``hello`` frames; the server's reply is the metadata."""
        self._conn = websocket_connect(self.address, deadline, self.max_frame_bytes)
        self._seq = 0
        try:
            self._send(
                "hello",
                {
                    "harness_version": f"pytest-pbs {_version()}",
                    "protocol_version": VLA_EVAL_PROTOCOL_VERSION,
                },
            )
            kind, payload, _ = self._receive(deadline, "hello reply", lambda frame: frame)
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

    def start_episode(self, task: str, seed: int | None) -> None:
        """Send ``episode_start`` (with the rollout's seed, where there is one)."""
        config: dict[str, object] = {"task": {"name": task}}
        if seed is not None:
            config["seed"] = int(seed)
        self._send("episode_start", config)

    def request(self, observation: Mapping[str, object], deadline: Deadline) -> dict[str, object]:
        """Send one ``observation`` frame, return the ``action`` payload of the same seq.

        Late answers to earlier observations are skipped, within the same deadline.
        """
        seq = self._send("observation", dict(observation))

        def accept(frame: tuple[str, dict[str, object], int]) -> dict[str, object] | None:
            kind, payload, answer_seq = frame
            if kind == "error":
                raise ServerErrorFrame(
                    f"error in the vla-eval server at {self.address}: "
                    f"{payload.get('error', payload)}"
                )
            if kind == "action" and answer_seq == seq:
                return payload
            if kind == "action" and isinstance(answer_seq, int) and answer_seq < seq:
                return None  # a late answer to an earlier observation: skip it
            raise RemoteProtocolError(
                f"vla-eval server at {self.address} answered observation {seq} with {kind!r} "
                f"(seq {answer_seq!r})"
            )

        return self._receive(deadline, "action", accept)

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
