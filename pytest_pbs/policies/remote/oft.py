"""OpenVLA-OFT's deployment server (``vla-scripts/deploy.py``), client side.

The server is a FastAPI app with ``json_numpy.patch()``: ``POST /act`` takes one JSON
observation with json-numpy arrays (:mod:`.codecs`): ``full_image`` (the third-person camera,
224 x 224 ``uint8``), the wrist image(s), ``state`` and ``instruction``; it answers the whole
action chunk (a list of arrays), or the JSON string ``"error"`` when the request failed (the
traceback stays in the server's log). A body ``{"encoded": <json text>}`` is accepted by the
server too, and answered double-encoded; both answer forms are read here.

The server reads every key with ``"wrist"`` in its name as one more image, in the order sent,
and tells nothing about the robot it serves, so the *deployment* is this client's option
(:data:`DEPLOYMENTS`, ``RemotePolicy(oft_deployment=...)`` or ``...?deployment=aloha`` in the
address), as OFT's own evaluation clients hard-code it:

- ``libero`` (``experiments/robot/libero/run_libero_eval.py``): ``full_image``,
  ``wrist_image``, an 8-d state; every action of the chunk executed, the gripper dimension
  mapped before execution: ``[0, 1] -> [-1, 1]``, binarised by sign, then its sign flipped (the
  model's 1 = open, LIBERO's -1 = open): :func:`oft_libero_gripper`;
- ``aloha`` (``experiments/robot/aloha/run_aloha_eval.py``): ``full_image`` (``cam_high``),
  ``left_wrist_image`` and ``right_wrist_image``, the 14-d joint state; the actions executed
  as sent (no gripper mapping).

OFT's request carries no seed (the server draws a diffusion head's noise from its own
generator), so none is sent.
"""

from __future__ import annotations

import http.client
import io
import socket
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import EpisodeOutcome, Observation
from pytest_pbs.policies.remote.codecs import json_dumps, json_loads
from pytest_pbs.policies.remote.openpi_wire import WireFormatError
from pytest_pbs.policies.remote.receive import (
    DEFAULT_MAX_FRAME_BYTES,
    Deadline,
    DeadlineReader,
    receive,
)
from pytest_pbs.policies.remote.transport import (
    ConnectionLost,
    RemotePolicyError,
    RemoteProtocolError,
    resize_with_pad,
    scene_image,
)

__all__ = [
    "DEPLOYMENTS",
    "OftDeployment",
    "OftObservationMapping",
    "OftTransport",
    "deployment",
    "oft_libero_gripper",
]

_IMAGES = "observation.images."


def oft_libero_gripper(chunk: np.ndarray) -> np.ndarray:
    """OpenVLA-OFT's LIBERO gripper mapping on the last dimension of every action.

    ``g -> -sign(2 g - 1)``: the model's gripper in ``[0, 1]`` (1 = open) becomes LIBERO's
    binary command (-1 = open, +1 = close), as ``normalize_gripper_action(binarize=True)``
    followed by ``invert_gripper_action`` in its LIBERO evaluation.
    """
    out = np.array(chunk, dtype=np.float64, copy=True)
    out[..., -1] = -np.sign(2.0 * out[..., -1] - 1.0)
    return out


@dataclass(frozen=True)
class OftDeployment:
    """What one OpenVLA-OFT deployment sends and how it executes the answer.

    Attributes
    ----------
    name : str
        ``"libero"`` or ``"aloha"``.
    image_camera : str
        The scene camera sent as ``full_image`` where the scene has it.
    wrist_keys : tuple of str
        The request keys of the wrist images, in the order the server reads them.
    wrist_cameras : tuple of str
        The scene cameras sent under ``wrist_keys`` where the scene has them.
    map_gripper : bool
        Apply :func:`oft_libero_gripper` to every answered chunk.
    action_dim : int
        The action length OFT's constants give this deployment (for messages).
    """

    name: str
    image_camera: str
    wrist_keys: tuple[str, ...]
    wrist_cameras: tuple[str, ...]
    map_gripper: bool
    action_dim: int


#: OpenVLA-OFT's deployments, as its evaluation clients send and execute them.
DEPLOYMENTS: dict[str, OftDeployment] = {
    "libero": OftDeployment(
        "libero", "agentview", ("wrist_image",), ("robot0_eye_in_hand",), True, 7
    ),
    "aloha": OftDeployment(
        "aloha",
        "cam_high",
        ("left_wrist_image", "right_wrist_image"),
        ("cam_left_wrist", "cam_right_wrist"),
        False,
        14,
    ),
}


def deployment(name: str | None) -> OftDeployment:
    """The deployment called ``name`` (``None``: LIBERO's).

    Raises
    ------
    PbsInputError
        For a name not in :data:`DEPLOYMENTS`.
    """
    key = "libero" if name is None else str(name).lower()
    if key not in DEPLOYMENTS:
        raise PbsInputError(
            f"unknown OpenVLA-OFT deployment {name!r}: expected one of {sorted(DEPLOYMENTS)} "
            "(oft_deployment= or ?deployment= in the address)"
        )
    return DEPLOYMENTS[key]


@dataclass(frozen=True)
class OftObservationMapping:
    """Scene observation -> OpenVLA-OFT's ``/act`` request.

    Attributes
    ----------
    image_camera : str or None
        Scene camera sent as ``full_image``; ``None``: the deployment's (``agentview``,
        ``cam_high``) where the scene has it, else the scene's first camera.
    wrist_camera : str or None
        LIBERO deployment: the scene camera sent as ``wrist_image``; ``None`` picks
        ``robot0_eye_in_hand`` where the scene has it, else its second camera. A missing wrist
        camera is not sent.
    size : int
        Side of the square images (224 for OpenVLA-OFT).
    mirror : bool or None
        Reverse image columns; ``None``: for LIBERO's cameras (OFT's LIBERO client turns
        robosuite's raw frame by 180 degrees, the upright image mirrored).
    deployment : str
        ``"libero"`` or ``"aloha"`` (:data:`DEPLOYMENTS`). ALOHA's requests need both wrist
        images: its cameras (``cam_left_wrist``, ``cam_right_wrist``) where the scene has them,
        else the scene's next two cameras.
    """

    image_camera: str | None = None
    wrist_camera: str | None = None
    size: int = 224
    mirror: bool | None = None
    deployment: str = "libero"

    def _cameras(self, observation: Observation) -> tuple[str, list[str]]:
        names = sorted(k[len(_IMAGES) :] for k in observation if k.startswith(_IMAGES))
        plan = deployment(self.deployment)
        image = self.image_camera or (plan.image_camera if plan.image_camera in names else None)
        if image is None:
            image = names[0] if names else plan.image_camera
        rest = [n for n in names if n != image]
        if plan.name == "libero":
            wrist = self.wrist_camera
            if wrist is None:
                wanted = plan.wrist_cameras[0]
                wrist = wanted if wanted in rest else (rest[0] if rest else None)
            return image, [wrist] if wrist is not None else []
        if all(c in rest for c in plan.wrist_cameras):
            return image, list(plan.wrist_cameras)
        if len(rest) < len(plan.wrist_keys):
            raise PbsInputError(
                f"OpenVLA-OFT's {plan.name} deployment sends {len(plan.wrist_keys)} wrist images "
                f"({', '.join(plan.wrist_keys)}) beside full_image; the scene has the cameras "
                f"{names} (expected {', '.join((plan.image_camera, *plan.wrist_cameras))})"
            )
        return image, rest[: len(plan.wrist_keys)]

    def _image(self, observation: Observation, camera: str) -> np.ndarray:
        image = scene_image(observation, camera, required=True)
        assert image is not None  # required=True raises instead
        mirror = (
            camera in ("agentview", "robot0_eye_in_hand") if self.mirror is None else self.mirror
        )
        if mirror:
            image = image[:, ::-1]
        return resize_with_pad(image, self.size, self.size)

    def __call__(self, observation: Observation) -> dict[str, object]:
        """The JSON body of one ``/act`` request (arrays still numpy; keys in the order the
        server reads its images)."""
        image, wrists = self._cameras(observation)
        request: dict[str, object] = {"full_image": self._image(observation, image)}
        keys = deployment(self.deployment).wrist_keys
        for key, camera in zip(keys, wrists, strict=False):
            if f"{_IMAGES}{camera}" in observation:
                request[key] = self._image(observation, camera)
        state = np.asarray(observation["observation.state"], dtype=np.float64).reshape(-1)
        request["state"] = state
        request["instruction"] = str(observation.get("task", ""))
        return request


class _DeadlineSocket:
    """What ``http.client.HTTPResponse`` reads from: the socket, through a
    :class:`DeadlineReader`."""

    def __init__(self, sock: socket.socket, deadline: Deadline, limit: int) -> None:
        self._reader = io.BufferedReader(DeadlineReader(sock, deadline, "answer", limit))

    def makefile(self, mode: str) -> io.BufferedReader[DeadlineReader]:
        return self._reader


class _Connection(http.client.HTTPConnection):
    """An HTTP connection whose responses are read within the current request's deadline."""

    deadline: Deadline | None = None
    limit: int = DEFAULT_MAX_FRAME_BYTES

    def __init__(self, host: str, port: int, **kwargs: Any) -> None:
        super().__init__(host, port, **kwargs)
        self.response_class = self._response  # type: ignore[assignment]

    def _response(self, sock: socket.socket, *args: Any, **kwargs: Any) -> http.client.HTTPResponse:
        assert self.deadline is not None  # set by OftTransport._post
        timed = _DeadlineSocket(sock, self.deadline, self.limit)
        return http.client.HTTPResponse(timed, *args, **kwargs)  # type: ignore[arg-type]


class _TlsConnection(_Connection, http.client.HTTPSConnection):
    """:class:`_Connection` over TLS."""


class OftTransport:
    """HTTP/1.1 keep-alive connection to an OpenVLA-OFT server's ``/act``.

    Parameters
    ----------
    address
        ``http://host:port/act``.
    max_frame_bytes
        The largest answer (headers and body) read from the server.
    """

    def __init__(self, address: str, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES) -> None:
        parts = urlsplit(address)
        self.address = address
        self.max_frame_bytes = int(max_frame_bytes)
        self._host = parts.hostname or "127.0.0.1"
        self._port = parts.port or (443 if parts.scheme == "https" else 80)
        self._path = parts.path or "/act"
        self._https = parts.scheme == "https"
        self._conn: _Connection | None = None

    @property
    def connected(self) -> bool:
        """Whether a connection is open."""
        return self._conn is not None

    def open(self, deadline: Deadline) -> dict[str, object]:
        """Open the TCP connection (HTTP has no handshake or metadata)."""
        cls = _TlsConnection if self._https else _Connection
        conn = cls(self._host, self._port, timeout=deadline.left("connection"))
        conn.limit = self.max_frame_bytes
        try:
            conn.connect()
        except OSError as exc:
            raise ConnectionLost(str(exc) or type(exc).__name__) from exc
        self._conn = conn
        return {}

    def _post(self, body: bytes, deadline: Deadline) -> tuple[int, bytes]:
        """One ``POST`` and its whole answer, every socket call within ``deadline``."""
        conn = self._conn
        if conn is None:
            raise ConnectionLost("not connected")
        conn.deadline = deadline
        conn.timeout = deadline.left("connection")  # a reconnect after a keep-alive close
        try:
            if conn.sock is not None:
                conn.sock.settimeout(deadline.left("request"))  # sendall: total, not per send
            conn.request(
                "POST", self._path, body=body, headers={"Content-Type": "application/json"}
            )
            response = conn.getresponse()
            return response.status, response.read()
        except TimeoutError:
            self.close()
            raise
        except RemotePolicyError:
            self.close()
            raise
        except (OSError, http.client.HTTPException) as exc:
            self.close()
            raise ConnectionLost(f"{type(exc).__name__}: {exc}") from exc

    def request(self, observation: Mapping[str, object], deadline: Deadline) -> dict[str, object]:
        """``POST /act``; the chunk comes back as ``{"actions": H x D}``."""
        body = json_dumps(dict(observation)).encode()
        status, data = receive(lambda d: self._post(body, d), deadline, "answer", lambda r: r)
        if status != 200:
            raise RemotePolicyError(
                f"OpenVLA-OFT server at {self.address} answered HTTP {status}: {data[:300]!r}"
            )
        return {"actions": self._chunk(data)}

    def _chunk(self, data: bytes) -> np.ndarray:
        try:
            answer = json_loads(data)
            if isinstance(answer, str) and answer != "error":
                answer = json_loads(answer)  # the double-encoded form
        except WireFormatError as exc:
            raise RemoteProtocolError(f"OpenVLA-OFT server at {self.address}: {exc}") from exc
        if isinstance(answer, str):
            raise RemotePolicyError(
                f'OpenVLA-OFT server at {self.address} answered "error" (its log has the '
                "traceback; the request needs full_image, state and instruction)"
            )
        try:
            return np.asarray(answer, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise RemoteProtocolError(
                f"OpenVLA-OFT server at {self.address} answered {type(answer).__name__}, not an "
                f"action chunk: {exc}"
            ) from exc

    def start_episode(self, task: str, seed: int | None) -> None:
        """OFT's server keeps no episode (and takes no seed)."""

    def end_episode(self, outcome: EpisodeOutcome) -> None:
        """OFT's server keeps no episode."""

    def close(self) -> None:
        """Close the TCP connection."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None
