"""A policy served over openpi's websocket protocol (pi0, pi0.5 or anything ``serve`` serves).

``--pbs-policy=ws://host:port`` in a pbs test means: this scene's observations go to an openpi
policy server, its action chunks come back. The protocol is openpi-client 0.1.2's:

1. the client opens ``ws://host:port`` (no compression, no size limit); the server's first
   frame is a binary msgpack **metadata** map;
2. per inference the client sends one binary msgpack observation, the server answers one binary
   msgpack map with ``"actions"`` (``H x action_dim``, an action chunk) and optional timing;
3. a server-side exception arrives as a **text** frame (the traceback), after which the server
   closes the connection: :class:`RemotePolicyError` here, an error outcome in a rollout.

Numpy arrays travel in openpi's msgpack encoding (:mod:`pytest_pbs.policies.openpi_io`); no
pickle anywhere. The client replans as openpi's LIBERO client does: it executes the first
``replan_steps`` actions of each chunk, then asks again.

The observation a server expects depends on the model: :class:`LiberoObservationMapping` builds
what openpi's LIBERO clients send (``observation/image``, ``observation/wrist_image`` 224 x 224
``uint8``, ``observation/state`` 8 floats, ``prompt``).
"""

from __future__ import annotations

import importlib.util
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.policies.base import Observation
from pytest_pbs.policies.openpi_io import packb, unpackb

__all__ = [
    "LiberoObservationMapping",
    "RemotePolicy",
    "RemotePolicyError",
    "RemoteStats",
    "parse_ws_uri",
    "resize_with_pad",
    "to_openpi_observation",
]

#: Observation keys of the scenes (LeRobot naming, see :mod:`pytest_pbs.sim.base`).
_STATE = "observation.state"
_TASK = "task"

ObservationMapping = Callable[[Observation], dict[str, Any]]


class RemotePolicyError(RuntimeError):
    """The policy server failed (its traceback is the message) or answered out of protocol."""


def parse_ws_uri(uri: str) -> str:
    """Validate a ``ws://host:port[/path]`` address (``wss://`` too) and return it.

    Raises
    ------
    PbsInputError
        If ``uri`` is not a websocket address with a host and a port.
    """
    parts = urlsplit(uri)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme not in ("ws", "wss") or not parts.hostname or port is None:
        raise PbsInputError(
            f"policy address {uri!r} is not a websocket address: expected ws://HOST:PORT "
            "(e.g. ws://gpu-box:8000 for an openpi server)"
        )
    return uri


def resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize keeping the aspect ratio, then pad with black to ``height x width`` (``uint8``).

    The geometry of ``openpi_client.image_tools.resize_with_pad`` (PIL bilinear, sizes
    truncated, the image centred in the padding); with PIL absent, a numpy bilinear resize.
    """
    img = np.asarray(image)
    if img.ndim != 3:
        raise PbsInputError(f"expected an H x W x C image, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(np.asarray(img, dtype=np.float64) * 255.0, 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    if (h, w) == (height, width):
        return np.ascontiguousarray(img)
    ratio = max(w / width, h / height)
    new_h, new_w = max(1, int(h / ratio)), max(1, int(w / ratio))
    resized = _resize_bilinear(np.ascontiguousarray(img), new_h, new_w)
    out = np.zeros((height, width, img.shape[2]), dtype=np.uint8)
    top_pad = max(0, (height - new_h) // 2)
    left_pad = max(0, (width - new_w) // 2)
    out[top_pad : top_pad + new_h, left_pad : left_pad + new_w] = resized
    return out


def _resize_bilinear(img: np.ndarray, new_h: int, new_w: int) -> np.ndarray:
    if img.shape[2] in (3, 4) and importlib.util.find_spec("PIL") is not None:
        from PIL import Image

        pil = Image.fromarray(img)
        return np.asarray(pil.resize((new_w, new_h), resample=Image.Resampling.BILINEAR))
    h, w = img.shape[:2]
    ys = (np.arange(new_h) + 0.5) * (h / new_h) - 0.5
    xs = (np.arange(new_w) + 0.5) * (w / new_w) - 0.5
    y0 = np.clip(np.floor(ys).astype(int), 0, h - 1)
    x0 = np.clip(np.floor(xs).astype(int), 0, w - 1)
    y1 = np.clip(y0 + 1, 0, h - 1)
    x1 = np.clip(x0 + 1, 0, w - 1)
    wy = np.clip(ys - y0, 0.0, 1.0)[:, None, None]
    wx = np.clip(xs - x0, 0.0, 1.0)[None, :, None]
    src = img.astype(np.float32)
    top = src[y0][:, x0] * (1 - wx) + src[y0][:, x1] * wx
    bottom = src[y1][:, x0] * (1 - wx) + src[y1][:, x1] * wx
    return np.clip(np.rint(top * (1 - wy) + bottom * wy), 0, 255).astype(np.uint8)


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
        finger joints); ``None`` sends whatever the scene gives.
    """

    image_camera: str = "agentview"
    wrist_camera: str = "robot0_eye_in_hand"
    size: int = 224
    mirror: bool = True
    state_dim: int | None = 8

    def _image(self, observation: Observation, camera: str, required: bool) -> np.ndarray:
        key = f"observation.images.{camera}"
        if key not in observation:
            if required:
                cams = sorted(k for k in observation if k.startswith("observation.images."))
                raise PbsInputError(f"observation has no {key!r} (cameras: {cams})")
            return np.zeros((self.size, self.size, 3), dtype=np.uint8)
        img = np.asarray(observation[key])
        if self.mirror:
            img = img[:, ::-1]
        return resize_with_pad(img, self.size, self.size)

    def __call__(self, observation: Observation) -> dict[str, Any]:
        """The openpi LIBERO observation for one scene observation."""
        state = np.asarray(observation[_STATE], dtype=np.float32).reshape(-1)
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


def to_openpi_observation(observation: Observation) -> dict[str, Any]:
    """Scene keys -> openpi-style keys, arrays unchanged (the inverse of
    :func:`pytest_pbs.policies.serve.from_openpi_observation`).

    ``observation.state`` -> ``observation/state``, ``observation.images.<cam>`` ->
    ``observation/<cam>``, ``task`` -> ``prompt``; other keys are kept.
    """
    out: dict[str, Any] = {}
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


@dataclass
class RemoteStats:
    """Timings of a :class:`RemotePolicy`, seconds.

    Attributes
    ----------
    inferences : int
        Round trips made (one per action chunk).
    round_trip : float
        Wall time of all round trips (encode, send, server time, receive, decode).
    server : float
        Inference time the server reported (openpi's ``server_timing.infer_ms``), if it did.
    actions : int
        Actions handed to the rollout.
    """

    inferences: int = 0
    round_trip: float = 0.0
    server: float = 0.0
    actions: int = 0
    per_call: list[float] = field(default_factory=list)


class RemotePolicy:
    """A :class:`~pytest_pbs.policies.base.Policy` that asks an openpi websocket server.

    Parameters
    ----------
    uri
        ``ws://host:port`` of the server.
    mapping
        Scene observation -> server observation; default :class:`LiberoObservationMapping`.
    replan_steps
        Actions executed from each chunk before the next inference (openpi's LIBERO client: 5).
    action_dim
        Expected action length (the chunk's last axis); ``None`` accepts any.
    connect_timeout
        Seconds to keep retrying while the server is not up yet.
    timeout
        Seconds to wait for one answer.
    api_key
        Sent as ``Authorization: Api-Key <key>`` (as openpi's client does), if given.
    """

    def __init__(
        self,
        uri: str,
        mapping: ObservationMapping | None = None,
        replan_steps: int = 5,
        action_dim: int | None = 7,
        connect_timeout: float = 30.0,
        timeout: float = 120.0,
        api_key: str | None = None,
    ) -> None:
        if isinstance(replan_steps, bool) or not isinstance(replan_steps, int) or replan_steps < 1:
            raise PbsInputError(f"replan_steps must be an integer >= 1, got {replan_steps!r}")
        self.uri = parse_ws_uri(uri)
        self.mapping: ObservationMapping = mapping or LiberoObservationMapping()
        self.replan_steps = replan_steps
        self.action_dim = action_dim
        self.connect_timeout = float(connect_timeout)
        self.timeout = float(timeout)
        self.api_key = api_key
        self.stats = RemoteStats()
        self._queue: deque[np.ndarray] = deque()
        self._conn: Any = None
        self._metadata: dict[str, Any] | None = None

    # ------------------------------------------------------------------ connection
    def _connect(self) -> Any:
        if self._conn is not None:
            return self._conn
        try:
            from websockets.sync.client import connect
        except ModuleNotFoundError as exc:
            raise PbsMissingExtraError("websockets", extra="remote") from exc
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        deadline = time.monotonic() + self.connect_timeout
        while True:
            try:
                # Entered as a context manager (websockets >= 17 warns otherwise); closed in
                # close().
                conn = connect(
                    self.uri,
                    compression=None,
                    max_size=None,
                    additional_headers=headers,
                    open_timeout=max(1.0, self.connect_timeout),
                ).__enter__()
                break
            except (ConnectionRefusedError, OSError) as exc:
                if time.monotonic() >= deadline:
                    raise RemotePolicyError(
                        f"no policy server at {self.uri} after {self.connect_timeout:.0f} s: {exc}"
                    ) from exc
                time.sleep(0.2)
        first = conn.recv(timeout=self.timeout)
        if isinstance(first, str):
            conn.close()
            raise RemotePolicyError(f"policy server at {self.uri} failed on connect:\n{first}")
        metadata = unpackb(first)
        if not isinstance(metadata, dict):
            conn.close()
            raise RemotePolicyError(
                f"policy server at {self.uri} sent {type(metadata).__name__} as its metadata "
                "frame; openpi servers send a map first"
            )
        self._metadata = metadata
        self._conn = conn
        return conn

    @property
    def metadata(self) -> dict[str, Any]:
        """The server's metadata frame (connects if needed)."""
        self._connect()
        assert self._metadata is not None  # set by _connect
        return self._metadata

    def close(self) -> None:
        """Close the connection (a later call reconnects)."""
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ inference
    def infer(self, request: Mapping[str, Any]) -> dict[str, Any]:
        """One round trip: send an observation in the server's format, return its answer.

        Raises
        ------
        RemotePolicyError
            If the server answers with an error (a text frame) or closes the connection.
        """
        conn = self._connect()
        payload = packb(dict(request))
        start = time.perf_counter()
        try:
            conn.send(payload)
            answer = conn.recv(timeout=self.timeout)
        except TimeoutError as exc:
            self.close()
            raise RemotePolicyError(
                f"policy server at {self.uri} gave no answer within {self.timeout:.0f} s"
            ) from exc
        except Exception as exc:
            self.close()
            raise RemotePolicyError(
                f"policy server at {self.uri} closed the connection: {exc}"
            ) from exc
        elapsed = time.perf_counter() - start
        if isinstance(answer, str):
            self.close()
            raise RemotePolicyError(f"error in the policy server at {self.uri}:\n{answer}")
        response = unpackb(answer)
        if not isinstance(response, dict):
            raise RemotePolicyError(
                f"policy server answered a {type(response).__name__}, expected a map with 'actions'"
            )
        self.stats.inferences += 1
        self.stats.round_trip += elapsed
        self.stats.per_call.append(elapsed)
        timing = response.get("server_timing")
        if isinstance(timing, dict) and "infer_ms" in timing:
            self.stats.server += float(timing["infer_ms"]) / 1000.0
        return response

    def _chunk(self, response: dict[str, Any]) -> np.ndarray:
        if "actions" not in response:
            raise RemotePolicyError(
                f"policy server answer has no 'actions' (keys: {sorted(map(str, response))})"
            )
        chunk = np.asarray(response["actions"], dtype=np.float64)
        if chunk.ndim == 1:
            chunk = chunk[None, :]
        if chunk.ndim != 2 or chunk.shape[0] == 0:
            raise RemotePolicyError(f"expected an H x action_dim chunk, got shape {chunk.shape}")
        if self.action_dim is not None and chunk.shape[1] < self.action_dim:
            raise RemotePolicyError(
                f"the server's actions have {chunk.shape[1]} values, the scene needs "
                f"{self.action_dim}"
            )
        if self.action_dim is not None:
            chunk = chunk[:, : self.action_dim]
        return chunk

    def reset(self) -> None:
        """Drop the remaining actions of the last chunk (the protocol has no reset message)."""
        self._queue.clear()

    def select_action(self, observation: Observation) -> np.ndarray:
        """The next action: from the current chunk, or from a new inference every
        ``replan_steps`` steps."""
        if not self._queue:
            chunk = self._chunk(self.infer(self.mapping(observation)))
            self._queue.extend(chunk[: self.replan_steps])
        self.stats.actions += 1
        return self._queue.popleft()
