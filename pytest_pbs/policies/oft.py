"""OpenVLA-OFT's deployment server (``vla-scripts/deploy.py``), client side.

The server is a FastAPI app with ``json_numpy.patch()``: ``POST /act`` takes one JSON
observation with json-numpy arrays (:mod:`.codecs`): ``full_image`` (the third-person camera,
224 x 224 ``uint8``), ``wrist_image``, ``state`` (8 floats for LIBERO) and ``instruction``; it
answers the whole action chunk (a list of 8 arrays of 7 for LIBERO), or the JSON string
``"error"`` when the request failed (the traceback stays in the server's log). A body
``{"encoded": <json text>}`` is accepted by the server too, and answered double-encoded; both
answer forms are read here.

OpenVLA-OFT's LIBERO evaluation executes every action of the chunk before it asks again, and
maps the gripper dimension before executing it: ``[0, 1] -> [-1, 1]``, binarised by sign, then
its sign flipped (the model's 1 = open, LIBERO's -1 = open): :func:`oft_libero_gripper`.
"""

from __future__ import annotations

import http.client
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from pytest_pbs.policies.base import EpisodeOutcome, Observation
from pytest_pbs.policies.codecs import json_dumps, json_loads
from pytest_pbs.policies.openpi_io import WireFormatError
from pytest_pbs.policies.transport import (
    ConnectionLost,
    RemotePolicyError,
    resize_with_pad,
    scene_image,
)

__all__ = ["OftObservationMapping", "OftTransport", "oft_libero_gripper"]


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
class OftObservationMapping:
    """Scene observation -> OpenVLA-OFT's ``/act`` request.

    Attributes
    ----------
    image_camera, wrist_camera : str or None
        Scene cameras sent as ``full_image`` and ``wrist_image``; ``None`` picks
        ``agentview`` / ``robot0_eye_in_hand`` where the scene has them, else its first and
        second camera. A missing wrist camera is not sent.
    size : int
        Side of the square images (224 for OpenVLA-OFT).
    mirror : bool or None
        Reverse image columns; ``None``: for LIBERO's cameras (OFT's LIBERO client turns
        robosuite's raw frame by 180 degrees, the upright image mirrored).
    """

    image_camera: str | None = None
    wrist_camera: str | None = None
    size: int = 224
    mirror: bool | None = None

    def _cameras(self, observation: Observation) -> tuple[str, str | None]:
        names = sorted(
            k[len("observation.images.") :]
            for k in observation
            if k.startswith("observation.images.")
        )
        image = self.image_camera or ("agentview" if "agentview" in names else None)
        if image is None:
            image = names[0] if names else "agentview"
        wrist = self.wrist_camera
        if wrist is None:
            rest = [n for n in names if n != image]
            wrist = (
                "robot0_eye_in_hand"
                if "robot0_eye_in_hand" in rest
                else (rest[0] if rest else None)
            )
        return image, wrist

    def _image(self, observation: Observation, camera: str) -> np.ndarray:
        image = scene_image(observation, camera, required=True)
        assert image is not None  # required=True raises instead
        mirror = (
            camera in ("agentview", "robot0_eye_in_hand") if self.mirror is None else self.mirror
        )
        if mirror:
            image = image[:, ::-1]
        return resize_with_pad(image, self.size, self.size)

    def __call__(self, observation: Observation) -> dict[str, Any]:
        """The JSON body of one ``/act`` request (arrays still numpy)."""
        image, wrist = self._cameras(observation)
        request: dict[str, Any] = {"full_image": self._image(observation, image)}
        if wrist is not None and f"observation.images.{wrist}" in observation:
            request["wrist_image"] = self._image(observation, wrist)
        request["state"] = np.asarray(observation["observation.state"], dtype=np.float64).reshape(
            -1
        )
        request["instruction"] = str(observation.get("task", ""))
        return request


class OftTransport:
    """HTTP/1.1 keep-alive connection to an OpenVLA-OFT server's ``/act``.

    Parameters
    ----------
    address
        ``http://host:port/act``.
    timeout
        Seconds to wait for each answer.
    """

    def __init__(self, address: str, timeout: float = 120.0) -> None:
        parts = urlsplit(address)
        self.address = address
        self.timeout = float(timeout)
        self._host = parts.hostname or "127.0.0.1"
        self._port = parts.port or (443 if parts.scheme == "https" else 80)
        self._path = parts.path or "/act"
        self._https = parts.scheme == "https"
        self._conn: http.client.HTTPConnection | None = None

    def open(self) -> dict[str, Any]:
        """Open the TCP connection (HTTP has no handshake or metadata)."""
        cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
        conn = cls(self._host, self._port, timeout=self.timeout)
        try:
            conn.connect()
        except OSError as exc:
            raise ConnectionLost(str(exc) or type(exc).__name__) from exc
        self._conn = conn
        return {}

    def request(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        """``POST /act``; the chunk comes back as ``{"actions": H x D}``."""
        if self._conn is None:
            raise ConnectionLost("not connected")
        body = json_dumps(dict(observation)).encode()
        try:
            self._conn.request(
                "POST", self._path, body=body, headers={"Content-Type": "application/json"}
            )
            response = self._conn.getresponse()
            data = response.read()
        except TimeoutError as exc:
            self.close()
            raise RemotePolicyError(
                f"OpenVLA-OFT server at {self.address} gave no answer within {self.timeout:g} s"
            ) from exc
        except (OSError, http.client.HTTPException) as exc:
            self.close()
            raise ConnectionLost(f"{type(exc).__name__}: {exc}") from exc
        if response.status != 200:
            raise RemotePolicyError(
                f"OpenVLA-OFT server at {self.address} answered HTTP {response.status}: "
                f"{data[:300]!r}"
            )
        try:
            answer = json_loads(data)
            if isinstance(answer, str) and answer != "error":
                answer = json_loads(answer)  # the double-encoded form
        except WireFormatError as exc:
            raise RemotePolicyError(f"OpenVLA-OFT server at {self.address}: {exc}") from exc
        if isinstance(answer, str):
            raise RemotePolicyError(
                f'OpenVLA-OFT server at {self.address} answered "error" (its log has the '
                "traceback; the request needs full_image, state and instruction)"
            )
        try:
            actions = np.asarray(answer, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise RemotePolicyError(
                f"OpenVLA-OFT server at {self.address} answered {type(answer).__name__}, not an "
                f"action chunk: {exc}"
            ) from exc
        return {"actions": actions}

    def start_episode(self, task: str) -> None:
        """OFT's server keeps no episode."""

    def end_episode(self, outcome: EpisodeOutcome) -> None:
        """OFT's server keeps no episode."""

    def close(self) -> None:
        """Close the TCP connection."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None
