"""openpi's websocket protocol (openpi-client 0.1.2), client side.

The server's first frame is a binary msgpack metadata map; per inference one binary msgpack
observation goes out and one map with ``"actions"`` (``H x action_dim``) comes back; a
server-side exception arrives as a *text* frame (the traceback, openpi's server sends one) and
the server closes that connection. Arrays travel in openpi's msgpack encoding
(:mod:`.openpi_wire`), never pickle. Replanning as openpi's LIBERO client: the first
``replan_steps`` (5) actions of each chunk, then a new inference. ``pytest-pbs serve`` speaks
this protocol too, and batches (:data:`BATCH_KEY`).

openpi's messages carry no seed: its server calls ``policy.infer(obs)`` and draws the sampling
noise from the server's own generator, so a rollout's seed cannot reach an openpi policy.
``pytest-pbs serve`` takes one (:data:`SEED_KEY`) and says so in its metadata.

:class:`LiberoObservationMapping` builds what openpi's LIBERO clients send
(``observation/image``, ``observation/wrist_image`` 224 x 224 ``uint8``, ``observation/state``
8 float64 values, ``prompt``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import EpisodeOutcome, Observation
from pytest_pbs.policies.remote.openpi_wire import WireFormatError, packb, unpackb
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

__all__ = [
    "BATCH_KEY",
    "SEED_KEY",
    "LiberoObservationMapping",
    "OpenpiTransport",
    "to_openpi_observation",
]

#: Observation keys of the scenes (LeRobot naming, see :mod:`pytest_pbs.core.interfaces`).
_STATE = "observation.state"
_TASK = "task"

#: The key of a batched request / answer to ``pytest-pbs serve`` (an extension of openpi's
#: protocol, used only when the server's metadata says ``capabilities.batch``).
BATCH_KEY = "__pbs_batch__"
#: The key of a request's ``[seed, chunk index]`` to ``pytest-pbs serve`` (sent only where the
#: server's metadata says ``capabilities.seed``): the chunk samples what chunk ``index`` of the
#: episode seeded ``seed`` samples in-process, so a served sampling checkpoint acts as it does
#: in-process.
SEED_KEY = "__pbs_seed__"


@dataclass(frozen=True)
class LiberoObservationMapping:
    """Scene observation -> what openpi's LIBERO clients send.

    Attributes
    ----------
    image_camera, wrist_camera : str
        Scene cameras sent as ``observation/image`` and ``observation/wrist_image``. A missing
        wrist camera is sent as a black image (say so in your results: pi0 never saw that).
    size : int
        Side the images are resized and padded to (224 for pi0 / pi0.5).
    mirror : bool
        Reverse image columns. Scenes give upright images; openpi's LIBERO models were trained
        on robosuite's raw frames rotated by 180 degrees, which is the upright image mirrored
        left-right (openpi's client does ``img[::-1, ::-1]`` on the raw frame).
    state_dim : int or None
        Required length of ``observation.state`` (8 for LIBERO: eef position, axis-angle, two
        finger joints); ``None`` sends whatever the scene gives. Sent as ``float64``, as
        openpi's LIBERO client does.
    """

    image_camera: str = "agentview"
    wrist_camera: str = "robot0_eye_in_hand"
    size: int = 224
    mirror: bool = True
    state_dim: int | None = 8

    @classmethod
    def for_scene(cls, scene: object) -> LiberoObservationMapping:
        """The mapping for ``scene``: LIBERO's cameras where it has them, else its first camera
        as the image and its second (if any) as the wrist image; the state as the scene gives
        it (8-d required for LIBERO scenes).

        Images of a scene that is not LIBERO's keep the scene's own ``image_size``: openpi's
        224 px is what its LIBERO models read, while a checkpoint trained on this scene (served
        with ``pytest-pbs serve``) reads the scene's frames, and a 224 px round trip would blur
        them (its map would differ from the same checkpoint's in-process map)."""
        cameras = tuple(getattr(scene, "camera_names", ()) or ())
        libero = str(getattr(scene, "name", "")).startswith("libero")
        state_dim = 8 if libero else None
        own_size = getattr(scene, "image_size", None)
        size = cls.size if libero or not isinstance(own_size, int) else own_size
        if not cameras or "agentview" in cameras:
            return cls(size=size, state_dim=state_dim)
        wrist = cameras[1] if len(cameras) > 1 else "robot0_eye_in_hand"
        return cls(image_camera=cameras[0], wrist_camera=wrist, size=size, state_dim=state_dim)

    def _image(self, observation: Observation, camera: str, required: bool) -> np.ndarray:
        img = scene_image(observation, camera, required)
        if img is None:
            return np.zeros((self.size, self.size, 3), dtype=np.uint8)
        if self.mirror:
            img = img[:, ::-1]
        return resize_with_pad(img, self.size, self.size)

    def __call__(self, observation: Observation) -> dict[str, object]:
        """The openpi LIBERO observation for one scene observation."""
        state = np.asarray(observation[_STATE], dtype=np.float64).reshape(-1)
        if self.state_dim is not None and state.shape != (self.state_dim,):
            raise PbsInputError(
                f"openpi's LIBERO clients send a {self.state_dim}-d state, the scene gives "
                f"{state.shape[0]} values (use the libero scene, or state_dim=None)"
            )
        return {
            "observation/image": self._image(observation, self.image_camera, True),
            "observation/wrist_image": self._image(observation, self.wrist_camera, False),
            "observation/state": state,
            "prompt": str(observation.get(_TASK, "")),
        }


def to_openpi_observation(observation: Observation) -> dict[str, object]:
    """Scene keys -> openpi-style keys, arrays unchanged (the inverse of
    :func:`pytest_pbs.policies.serve.from_openpi_observation`).

    ``observation.state`` -> ``observation/state``, ``observation.images.<cam>`` ->
    ``observation/<cam>``, ``task`` -> ``prompt``; other keys are kept.
    """
    out: dict[str, object] = {}
    for key, value in observation.items():
        if key == _TASK:
            out["prompt"] = str(value)
        elif key.startswith("observation.images."):
            out["observation/" + key[len("observation.images.") :]] = np.asarray(value)
        elif key.startswith("observation."):
            out["observation/" + key[len("observation.") :]] = np.asarray(value)
        else:
            out[key] = value
    return out


class OpenpiTransport:
    """One openpi websocket connection (openpi-client 0.1.2's protocol).

    Parameters
    ----------
    address
        ``ws://host:port``.
    api_key
        Sent as ``Authorization: Api-Key <key>``, as openpi's client does.
    max_frame_bytes
        The largest frame read from the server.
    """

    def __init__(
        self,
        address: str,
        api_key: str | None = None,
        max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES,
    ) -> None:
        self.address = address
        self.api_key = api_key
        self.max_frame_bytes = int(max_frame_bytes)
        self._conn: ClientConnection | None = None
        self.metadata: dict[str, object] = {}

    @property
    def connected(self) -> bool:
        """Whether a connection is open."""
        return self._conn is not None

    def open(self, deadline: Deadline) -> dict[str, object]:
        """Connect; the server's first frame is its metadata."""
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        self._conn = websocket_connect(self.address, deadline, self.max_frame_bytes, headers)
        try:
            metadata = receive(self._read, deadline, "metadata frame", self._metadata)
        except ConnectionLost as exc:
            self.close()
            raise RemotePolicyError(
                f"policy server at {self.address} closed the connection before its metadata "
                f"frame: {exc}"
            ) from exc
        except RemotePolicyError:
            self.close()
            raise
        self.metadata = metadata
        return metadata

    def _read(self, deadline: Deadline) -> bytes | str:
        return websocket_frame(self._conn, deadline, "answer")

    def _metadata(self, frame: bytes | str) -> dict[str, object]:
        if isinstance(frame, str):
            raise RemotePolicyError(
                f"policy server at {self.address} failed on connect:\n{frame[:2000]}"
            )
        try:
            metadata = unpackb(frame)
        except WireFormatError as exc:
            raise RemoteProtocolError(
                f"policy server at {self.address} sent an unreadable metadata frame: {exc}"
            ) from exc
        if not isinstance(metadata, dict):
            raise RemoteProtocolError(
                f"policy server at {self.address} sent {type(metadata).__name__} as its metadata "
                "frame; openpi servers send a map first"
            )
        return metadata

    def _answer(self, frame: bytes | str) -> dict[str, object]:
        if isinstance(frame, str):
            self.close()  # openpi's server closes after the traceback
            raise RemotePolicyError(
                f"error in the policy server at {self.address}:\n{frame[:2000]}"
            )
        try:
            response = unpackb(frame)
        except WireFormatError as exc:
            raise RemoteProtocolError(f"policy server at {self.address}: {exc}") from exc
        if not isinstance(response, dict):
            raise RemoteProtocolError(
                f"policy server at {self.address} answered a {type(response).__name__}, "
                "expected a map with 'actions'"
            )
        return response

    def _round_trip(self, message: Mapping[str, object], deadline: Deadline) -> dict[str, object]:
        from websockets.exceptions import ConnectionClosed

        if self._conn is None:
            raise ConnectionLost("not connected")
        try:
            self._conn.send(packb(dict(message)))
        except (ConnectionClosed, OSError) as exc:
            self.close()
            raise ConnectionLost(f"connection closed: {exc}") from exc
        try:
            return receive(self._read, deadline, "answer", self._answer)
        except (ConnectionLost, RemotePolicyError):
            self.close()
            raise

    def request(self, observation: Mapping[str, object], deadline: Deadline) -> dict[str, object]:
        """One openpi inference."""
        return self._round_trip(observation, deadline)

    def request_batch(
        self, observations: list[Mapping[str, object]], deadline: Deadline
    ) -> list[dict[str, object] | str]:
        """Several inferences in one request (``pytest-pbs serve`` only): an answer map or an
        error message per observation."""
        response = self._round_trip({BATCH_KEY: [dict(o) for o in observations]}, deadline)
        answers = response.get(BATCH_KEY)
        if not isinstance(answers, list) or len(answers) != len(observations):
            raise RemoteProtocolError(
                f"policy server at {self.address} answered a batch of {len(observations)} "
                f"without {len(observations)} answers"
            )
        out: list[dict[str, object] | str] = []
        for answer in answers:
            if isinstance(answer, dict) and "error" in answer and "actions" not in answer:
                out.append(f"error in the policy server at {self.address}:\n{answer['error']}")
            elif isinstance(answer, dict):
                out.append(answer)
            else:
                out.append(f"policy server at {self.address} answered {type(answer).__name__}")
        return out

    def start_episode(self, task: str, seed: int | None) -> None:
        """openpi has no episode messages."""

    def end_episode(self, outcome: EpisodeOutcome) -> None:
        """openpi has no episode messages."""

    def close(self) -> None:
        """Close the websocket."""
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None
