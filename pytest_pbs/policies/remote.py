"""A policy behind a server: openpi (pi0, pi0.5), vla-eval, or OpenVLA-OFT's HTTP server.

``--pbs-policy`` in the examples (through :func:`pytest_pbs.policies.open_policy`) takes

- ``ws://HOST:PORT`` (or ``wss://``): **openpi**'s websocket protocol (openpi-client 0.1.2):
  the server's first frame is a binary msgpack metadata map; per inference one binary msgpack
  observation goes out and one map with ``"actions"`` (``H x action_dim``) comes back; a
  server-side exception arrives as a *text* frame (the traceback) and the server closes that
  connection. Arrays travel in openpi's msgpack encoding (:mod:`.openpi_io`), never pickle.
  Replanning as openpi's LIBERO client: the first ``replan_steps`` (5) actions of each chunk,
  then a new inference. ``pytest-pbs serve`` speaks this protocol too, and batches.
- ``vla-eval://HOST:PORT``: the **vla-eval** harness's websocket protocol (:mod:`.vla_eval`):
  ``hello`` handshake, ``episode_start`` / ``observation`` -> ``action`` / ``episode_end``;
  the server chunks, so one observation gets one action.
- ``http://HOST:PORT/act``: **OpenVLA-OFT**'s deployment server (:mod:`.oft`): ``POST /act``
  with json-numpy arrays, a whole chunk back, all of it executed before the next request.

:class:`RemotePolicy` is also a *batched* policy: ``reset_slot`` / ``select_actions`` keep one
episode per slot, each with its own connection and action queue; requests of several slots are
in flight at once (one batched request where the server is ``pytest-pbs serve``, which says so
in its metadata). Connections that break are reopened with backoff (``retries`` times, then a
:class:`RemotePolicyError` naming the address); each request waits at most ``timeout`` seconds.

What the server receives depends on the model; :class:`LiberoObservationMapping` builds what
openpi's LIBERO clients send (``observation/image``, ``observation/wrist_image`` 224 x 224
``uint8``, ``observation/state`` 8 float64 values, ``prompt``).
"""

from __future__ import annotations

import functools
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal
from urllib.parse import urlsplit

import numpy as np

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.policies import oft, vla_eval
from pytest_pbs.policies.base import EpisodeOutcome, Observation, SlotErrors
from pytest_pbs.policies.openpi_io import WireFormatError, packb, unpackb
from pytest_pbs.policies.transport import (
    ConnectionLost,
    RemotePolicyError,
    Transport,
    resize_with_pad,
    scene_image,
)

__all__ = [
    "LiberoObservationMapping",
    "OpenpiTransport",
    "RemoteBatchError",
    "RemoteChunkWarning",
    "RemotePolicy",
    "RemotePolicyError",
    "RemoteStats",
    "parse_policy_address",
    "parse_ws_uri",
    "resize_with_pad",
    "to_openpi_observation",
]

#: Observation keys of the scenes (LeRobot naming, see :mod:`pytest_pbs.sim.base`).
_STATE = "observation.state"
_TASK = "task"

ObservationMapping = Callable[[Observation], dict[str, Any]]
ActionTransform = Callable[[np.ndarray], np.ndarray]
Protocol = Literal["openpi", "vla-eval", "oft"]

#: The key of a batched request / answer to ``pytest-pbs serve`` (an extension of openpi's
#: protocol, used only when the server's metadata says ``capabilities.batch``).
BATCH_KEY = "__pbs_batch__"


class RemoteChunkWarning(UserWarning):
    """A server's action chunk is shorter than the replanning horizon."""


class RemoteBatchError(RemotePolicyError, SlotErrors):
    """Some slots of a :meth:`RemotePolicy.select_actions` call failed; the others have their
    actions (a ``SlotErrors``, so the batched runner fails only those slots).

    Attributes
    ----------
    errors : dict of int to Exception
        The failed slots and what each raised.
    actions : dict of int to numpy.ndarray
        The actions of the slots that did not fail.
    """

    def __init__(
        self, errors: Mapping[int, BaseException], actions: Mapping[int, np.ndarray]
    ) -> None:
        self.errors = dict(errors)
        self.actions = dict(actions)
        Exception.__init__(
            self,
            f"{len(self.errors)} slot(s) failed: "
            + "; ".join(f"slot {s}: {e}" for s, e in sorted(self.errors.items())),
        )


_FORMS = (
    "ws://HOST:PORT (openpi), vla-eval://HOST:PORT (vla-eval), http://HOST:PORT/act (OpenVLA-OFT)"
)


def parse_policy_address(uri: str) -> tuple[Protocol, str]:
    """The protocol of a policy-server address, and the address to connect to.

    ``ws://`` / ``wss://`` -> openpi (unchanged); ``vla-eval://H:P`` -> vla-eval at
    ``ws://H:P``; ``http(s)://H:P[/act]`` -> OpenVLA-OFT at ``http(s)://H:P/act``.

    Raises
    ------
    PbsInputError
        If ``uri`` is none of these or has no host or port.
    """
    parts = urlsplit(uri)
    try:
        port = parts.port
    except ValueError:
        port = None
    if (
        not parts.hostname
        or port is None
        or parts.scheme
        not in (
            "ws",
            "wss",
            "vla-eval",
            "http",
            "https",
        )
    ):
        raise PbsInputError(
            f"policy address {uri!r} is not a policy-server address: expected {_FORMS}"
        )
    netloc = (
        f"{parts.hostname}:{port}" if ":" not in parts.hostname else f"[{parts.hostname}]:{port}"
    )
    if parts.scheme in ("ws", "wss"):
        return "openpi", uri
    if parts.scheme == "vla-eval":
        return "vla-eval", f"ws://{netloc}{parts.path}"
    path = parts.path if parts.path not in ("", "/") else "/act"
    return "oft", f"{parts.scheme}://{netloc}{path}"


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
    def for_scene(cls, scene: Any) -> LiberoObservationMapping:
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

    def __call__(self, observation: Observation) -> dict[str, Any]:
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


# ---------------------------------------------------------------------- openpi transport
def _websockets_connect() -> Any:
    try:
        from websockets.sync.client import connect
    except ModuleNotFoundError as exc:
        raise PbsMissingExtraError("websockets", extra="remote") from exc
    return connect


class OpenpiTransport:
    """One openpi websocket connection (openpi-client 0.1.2's protocol).

    Parameters
    ----------
    address
        ``ws://host:port``.
    timeout
        Seconds to wait for the first frame and for each answer.
    api_key
        Sent as ``Authorization: Api-Key <key>``, as openpi's client does.
    """

    def __init__(self, address: str, timeout: float = 120.0, api_key: str | None = None) -> None:
        self.address = address
        self.timeout = float(timeout)
        self.api_key = api_key
        self._conn: Any = None
        self.metadata: dict[str, Any] = {}

    def open(self) -> dict[str, Any]:
        """Connect; the server's first frame is its metadata."""
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

        connect = _websockets_connect()
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        try:
            conn = connect(
                self.address,
                compression=None,
                max_size=None,
                additional_headers=headers,
                open_timeout=self.timeout,
                ping_interval=None,
            ).__enter__()  # websockets >= 17 wants the context manager; closed in close()
        except (InvalidHandshake, InvalidURI) as exc:
            raise RemotePolicyError(
                f"policy server at {self.address} refused the websocket handshake: {exc}"
            ) from exc
        except OSError as exc:  # refused, unreachable, open timeout
            raise ConnectionLost(str(exc) or type(exc).__name__) from exc
        try:
            first = conn.recv(timeout=self.timeout)
        except TimeoutError:
            conn.close()
            raise RemotePolicyError(
                f"policy server at {self.address} accepted the connection but sent no metadata "
                f"frame within {self.timeout:g} s (openpi servers send one first; is this an "
                "openpi server?)"
            ) from None
        except ConnectionClosed as exc:
            raise RemotePolicyError(
                f"policy server at {self.address} closed the connection before its metadata "
                f"frame: {exc}"
            ) from exc
        if isinstance(first, str):
            conn.close()
            raise RemotePolicyError(f"policy server at {self.address} failed on connect:\n{first}")
        try:
            metadata = unpackb(first)
        except WireFormatError as exc:
            conn.close()
            raise RemotePolicyError(
                f"policy server at {self.address} sent an unreadable metadata frame: {exc}"
            ) from exc
        if not isinstance(metadata, dict):
            conn.close()
            raise RemotePolicyError(
                f"policy server at {self.address} sent {type(metadata).__name__} as its metadata "
                "frame; openpi servers send a map first"
            )
        self._conn = conn
        self.metadata = metadata
        return metadata

    def _round_trip(self, message: Mapping[str, Any]) -> dict[str, Any]:
        from websockets.exceptions import ConnectionClosed

        if self._conn is None:
            raise ConnectionLost("not connected")
        payload = packb(dict(message))
        try:
            self._conn.send(payload)
            answer = self._conn.recv(timeout=self.timeout)
        except TimeoutError as exc:
            self.close()
            raise RemotePolicyError(
                f"policy server at {self.address} gave no answer within {self.timeout:g} s"
            ) from exc
        except (ConnectionClosed, OSError) as exc:
            self.close()
            raise ConnectionLost(f"connection closed: {exc}") from exc
        if isinstance(answer, str):
            self.close()  # openpi's server closes after the traceback
            raise RemotePolicyError(f"error in the policy server at {self.address}:\n{answer}")
        try:
            response = unpackb(answer)
        except WireFormatError as exc:
            raise RemotePolicyError(f"policy server at {self.address}: {exc}") from exc
        if not isinstance(response, dict):
            raise RemotePolicyError(
                f"policy server at {self.address} answered a {type(response).__name__}, "
                "expected a map with 'actions'"
            )
        return response

    def request(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        """One openpi inference."""
        return self._round_trip(observation)

    def request_batch(self, observations: list[Mapping[str, Any]]) -> list[dict[str, Any] | str]:
        """Several inferences in one request (``pytest-pbs serve`` only): an answer map or an
        error message per observation."""
        response = self._round_trip({BATCH_KEY: [dict(o) for o in observations]})
        answers = response.get(BATCH_KEY)
        if not isinstance(answers, list) or len(answers) != len(observations):
            raise RemotePolicyError(
                f"policy server at {self.address} answered a batch of {len(observations)} "
                f"without {len(observations)} answers"
            )
        out: list[dict[str, Any] | str] = []
        for answer in answers:
            if isinstance(answer, dict) and "error" in answer and "actions" not in answer:
                out.append(f"error in the policy server at {self.address}:\n{answer['error']}")
            elif isinstance(answer, dict):
                out.append(answer)
            else:
                out.append(f"policy server at {self.address} answered {type(answer).__name__}")
        return out

    def start_episode(self, task: str) -> None:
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


# ---------------------------------------------------------------------- the policy
@dataclass
class RemoteStats:
    """Timings of a :class:`RemotePolicy`, seconds.

    Attributes
    ----------
    inferences : int
        Round trips made (one per action chunk; a batched request counts once per slot).
    round_trip : float
        Wall time of all round trips (encode, send, server time, receive, decode).
    server : float
        Inference time the server reported (openpi's ``server_timing.infer_ms``), if it did.
    actions : int
        Actions handed to the rollout.
    reconnects : int
        Connections reopened after one broke.
    per_call : list of float
        Wall time of each round trip.
    """

    inferences: int = 0
    round_trip: float = 0.0
    server: float = 0.0
    actions: int = 0
    reconnects: int = 0
    per_call: list[float] = field(default_factory=list)


@dataclass
class _Slot:
    """One episode stream: its connection, its action queue, its episode state."""

    transport: Transport
    queue: deque[np.ndarray] = field(default_factory=deque)
    open: bool = False
    episode_started: bool = False


class RemotePolicy:
    """A :class:`~pytest_pbs.policies.base.Policy` (and batched policy) asking a server.

    Parameters
    ----------
    uri
        ``ws://host:port`` (openpi), ``vla-eval://host:port`` or ``http://host:port/act``
        (OpenVLA-OFT); see :func:`parse_policy_address`.
    mapping
        Scene observation -> server observation; default per protocol
        (:class:`LiberoObservationMapping`, :class:`~.vla_eval.VlaEvalObservationMapping`,
        :class:`~.oft.OftObservationMapping`).
    replan_steps
        Actions executed from each chunk before the next inference; ``"chunk"`` executes all
        of it. Default: the ``action_horizon`` a server's metadata advertises (``pytest-pbs
        serve`` sends the checkpoint's ``n_action_steps``, so a served checkpoint acts as it does
        in-process), else per protocol: openpi 5 (its LIBERO client), vla-eval and OFT
        ``"chunk"``.
    action_dim
        Expected action length (the chunk's last axis); ``None`` accepts any. A wider chunk is
        an error, never silently cut.
    connect_timeout
        Seconds to keep retrying while the server is not up yet.
    timeout
        Seconds to wait for the handshake and for each answer.
    api_key
        openpi only: sent as ``Authorization: Api-Key <key>``.
    retries, backoff
        After a broken connection: reopen up to ``retries`` times, waiting ``backoff``,
        ``2 * backoff``, ... seconds, before a :class:`RemotePolicyError` naming the address.
    action_transform
        Applied to each chunk after the checks; default per protocol (OFT: its LIBERO gripper
        mapping, :func:`~.oft.oft_libero_gripper`).
    """

    def __init__(
        self,
        uri: str,
        mapping: ObservationMapping | None = None,
        replan_steps: int | Literal["chunk"] | None = None,
        action_dim: int | None = 7,
        connect_timeout: float = 30.0,
        timeout: float = 120.0,
        api_key: str | None = None,
        retries: int = 3,
        backoff: float = 0.2,
        action_transform: ActionTransform | None = None,
    ) -> None:
        self.protocol, self.address = parse_policy_address(uri)
        self.uri = uri
        #: replan_steps left to its default: the server's advertised horizon may set it
        self._replan_from_server = replan_steps is None
        if replan_steps is None:
            replan_steps = 5 if self.protocol == "openpi" else "chunk"
        if replan_steps != "chunk" and (
            isinstance(replan_steps, bool) or not isinstance(replan_steps, int) or replan_steps < 1
        ):
            raise PbsInputError(
                f"replan_steps must be an integer >= 1 or 'chunk', got {replan_steps!r}"
            )
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise PbsInputError(f"retries must be an integer >= 0, got {retries!r}")
        self.replan_steps: int | None = None if replan_steps == "chunk" else int(replan_steps)
        self.action_dim = action_dim
        self.connect_timeout = float(connect_timeout)
        self.timeout = float(timeout)
        self.api_key = api_key
        self.retries = retries
        self.backoff = float(backoff)
        default_mapping: ObservationMapping
        if self.protocol == "openpi":
            default_mapping = LiberoObservationMapping()
            self._make: Callable[[], Transport] = lambda: OpenpiTransport(
                self.address, self.timeout, self.api_key
            )
        elif self.protocol == "vla-eval":
            default_mapping = vla_eval.VlaEvalObservationMapping()
            self._make = lambda: vla_eval.VlaEvalTransport(self.address, self.timeout)
        else:
            default_mapping = oft.OftObservationMapping()
            self._make = lambda: oft.OftTransport(self.address, self.timeout)
            if action_transform is None:
                action_transform = oft.oft_libero_gripper
        self.mapping: ObservationMapping = mapping or default_mapping
        self.action_transform = action_transform
        self.stats = RemoteStats()
        self._stats_lock = threading.Lock()
        self._slots: dict[int, _Slot] = {}
        self._batch_transport: OpenpiTransport | None = None
        self._metadata: dict[str, Any] | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._warned_short = False

    @property
    def path(self) -> str:
        """The server address (what a report names as the policy)."""
        return self.uri

    def __repr__(self) -> str:
        return f"RemotePolicy({self.protocol} at {self.address!r})"

    # ------------------------------------------------------------------ connections
    def _slot(self, slot: int) -> _Slot:
        if slot not in self._slots:
            self._slots[slot] = _Slot(self._make())
        return self._slots[slot]

    def _open(self, transport: Transport) -> dict[str, Any]:
        """Open ``transport``, retrying for ``connect_timeout`` while nothing listens."""
        deadline = time.monotonic() + self.connect_timeout
        wait = self.backoff
        while True:
            try:
                metadata = transport.open()
            except ConnectionLost as exc:
                if time.monotonic() >= deadline:
                    raise RemotePolicyError(
                        f"no policy server at {self.address} after "
                        f"{self.connect_timeout:g} s: {exc}"
                    ) from exc
                time.sleep(min(wait, max(0.0, deadline - time.monotonic()) + 0.01))
                wait = min(wait * 2, 2.0)
                continue
            if self._metadata is None:
                self._metadata = metadata
                self._adopt_advertised_horizon(metadata)
            return metadata

    def _adopt_advertised_horizon(self, metadata: Mapping[str, Any]) -> None:
        """Execute as many actions per chunk as the server says its policy does.

        Only when ``replan_steps`` was left to its default: otherwise the protocol's default
        (openpi's 5) would run a checkpoint served by ``pytest-pbs serve`` (10 actions per chunk,
        say) differently from the same checkpoint in-process, and its map would differ.
        """
        horizon = metadata.get("action_horizon")
        if not self._replan_from_server or isinstance(horizon, bool):
            return
        if isinstance(horizon, int) and horizon >= 1:
            self.replan_steps = horizon

    def _ensure_open(self, state: _Slot) -> None:
        if not state.open:
            self._open(state.transport)
            state.open = True

    def _with_retries(self, state: _Slot, call: Callable[[], Any]) -> Any:
        """``call()`` on an open connection; reopen and repeat after a broken one."""
        attempt = 0
        while True:
            self._ensure_open(state)
            try:
                return call()
            except ConnectionLost as exc:
                state.open = False
                state.transport.close()
                if attempt >= self.retries:
                    raise RemotePolicyError(
                        f"policy server at {self.address}: connection lost {attempt + 1} times "
                        f"in a row, last: {exc}"
                    ) from exc
                time.sleep(self.backoff * 2**attempt)
                attempt += 1
                self.stats.reconnects += 1

    @property
    def metadata(self) -> dict[str, Any]:
        """The server's metadata (openpi's first frame, vla-eval's ``hello``); connects."""
        if self._metadata is None:
            self._ensure_open(self._slot(0))
        assert self._metadata is not None  # set by _open
        return self._metadata

    def close(self) -> None:
        """Close every connection (a later call reconnects)."""
        for state in self._slots.values():
            state.transport.close()
            state.open = False
        if self._batch_transport is not None:
            self._batch_transport.close()
            self._batch_transport = None
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ inference
    def infer(self, request: Mapping[str, Any], slot: int = 0) -> dict[str, Any]:
        """One round trip on ``slot``'s connection: an observation in the server's format in,
        its answer out.

        Raises
        ------
        RemotePolicyError
            If the server answers with an error, out of protocol, not within ``timeout``, or
            stays unreachable after ``retries`` reconnects.
        """
        state = self._slot(slot)
        start = time.perf_counter()
        response: dict[str, Any] = self._with_retries(
            state, lambda: state.transport.request(request)
        )
        self._count(response, time.perf_counter() - start)
        return response

    def _count(self, response: Mapping[str, Any], elapsed: float) -> None:
        with self._stats_lock:  # slots answer from several threads
            self._count_locked(response, elapsed)

    def _count_locked(self, response: Mapping[str, Any], elapsed: float) -> None:
        self.stats.inferences += 1
        self.stats.round_trip += elapsed
        self.stats.per_call.append(elapsed)
        timing = response.get("server_timing")
        if isinstance(timing, dict) and "infer_ms" in timing:
            self.stats.server += float(timing["infer_ms"]) / 1000.0

    def _chunk(self, response: Mapping[str, Any]) -> np.ndarray:
        if "actions" not in response:
            raise RemotePolicyError(
                f"policy server at {self.address} answered without 'actions' "
                f"(keys: {sorted(map(str, response))})"
            )
        chunk = np.asarray(response["actions"], dtype=np.float64)
        if chunk.ndim == 1:
            chunk = chunk[None, :]
        if chunk.ndim != 2 or chunk.shape[0] == 0:
            raise RemotePolicyError(
                f"policy server at {self.address}: expected an H x action_dim chunk, got shape "
                f"{chunk.shape}"
            )
        if self.action_dim is not None and chunk.shape[1] != self.action_dim:
            raise RemotePolicyError(
                f"policy server at {self.address} answered {chunk.shape[1]}-d actions, the "
                f"scene takes {self.action_dim}-d ones (check the served model, or pass "
                "action_dim=None and an action_transform that selects the dimensions)"
            )
        short = self.replan_steps is not None and chunk.shape[0] < self.replan_steps
        if short and not self._warned_short:
            warnings.warn(
                f"policy server at {self.address} answered a chunk of {chunk.shape[0]} "
                f"actions, shorter than replan_steps={self.replan_steps}: all of it is "
                "executed and the next step asks again",
                RemoteChunkWarning,
                stacklevel=3,
            )
            self._warned_short = True
        if self.action_transform is not None:
            chunk = np.asarray(self.action_transform(chunk), dtype=np.float64)
        return chunk

    def _queue(self, state: _Slot, chunk: np.ndarray) -> None:
        state.queue.extend(chunk if self.replan_steps is None else chunk[: self.replan_steps])

    def _start_episode(self, state: _Slot, observation: Observation) -> None:
        if not state.episode_started:
            task = str(observation.get(_TASK, ""))
            self._with_retries(state, lambda: state.transport.start_episode(task))
            state.episode_started = True

    # ------------------------------------------------------------------ Policy
    def reset(self) -> None:
        """A new episode: drop the rest of the last chunk (vla-eval: a new ``episode_start``)."""
        self.reset_slot(0)

    def select_action(self, observation: Observation) -> np.ndarray:
        """The next action: from the current chunk, or from a new inference every
        ``replan_steps`` steps."""
        state = self._slot(0)
        if not state.queue:
            self._start_episode(state, observation)
            self._queue(state, self._chunk(self.infer(self.mapping(observation), slot=0)))
        self.stats.actions += 1
        return state.queue.popleft()

    def end_episode(self, outcome: EpisodeOutcome) -> None:
        """Tell the server how the episode ended (vla-eval's ``episode_end``)."""
        self.end_slot(0, outcome)

    # ------------------------------------------------------------------ BatchedPolicy
    def reads_next_observation(self, slot: int) -> bool:
        """Whether the next :meth:`select_actions` call sends ``slot``'s observation: only
        when that slot's chunk ran out (the runner skips rendering the others)."""
        state = self._slots.get(slot)
        return state is None or not state.queue

    def reset_slot(self, slot: int) -> None:
        """A new episode starts in ``slot`` (its own connection and action queue)."""
        state = self._slot(slot)
        state.queue.clear()
        state.episode_started = False

    def end_slot(self, slot: int, outcome: EpisodeOutcome) -> None:
        """The episode in ``slot`` ended with ``outcome``."""
        state = self._slots.get(slot)
        if state is None or not state.episode_started:
            return
        state.episode_started = False
        if state.open:
            try:
                state.transport.end_episode(outcome)
            except ConnectionLost:
                state.open = False
                state.transport.close()

    def select_actions(self, observations: Mapping[int, Observation]) -> dict[int, np.ndarray]:
        """The next action of every slot in ``observations``; the slots whose chunk ran out
        are asked for together (one batched request where the server batches, else one
        request per slot, all in flight at once).

        Raises
        ------
        RemoteBatchError
            If some slots failed: ``errors`` names them, ``actions`` holds the others'.
        """
        need = [s for s in observations if not self._slot(s).queue]
        errors: dict[int, BaseException] = {}
        if need:
            requests: dict[int, dict[str, Any]] = {}
            for s in need:
                try:
                    requests[s] = self.mapping(observations[s])
                except Exception as exc:
                    errors[s] = exc
            for s, outcome in self._infer_many(requests, observations).items():
                if isinstance(outcome, BaseException):
                    errors[s] = outcome
                else:
                    try:
                        self._queue(self._slots[s], self._chunk(outcome))
                    except RemotePolicyError as exc:
                        errors[s] = exc
        actions: dict[int, np.ndarray] = {}
        for s in observations:
            if s not in errors:
                actions[s] = self._slots[s].queue.popleft()
                self.stats.actions += 1
        if errors:
            raise RemoteBatchError(errors, actions)
        return actions

    def _infer_many(
        self, requests: dict[int, dict[str, Any]], observations: Mapping[int, Observation]
    ) -> dict[int, dict[str, Any] | RemotePolicyError]:
        if not requests:
            return {}
        batch = self._batch_size()
        if batch > 1 and len(requests) > 1:
            return self._infer_batched(requests, batch)
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=32, thread_name_prefix="pbs-remote")

        def one(s: int) -> dict[str, Any] | RemotePolicyError:
            try:
                self._start_episode(self._slot(s), observations[s])
                return self.infer(requests[s], slot=s)
            except RemotePolicyError as exc:
                return exc

        futures = {s: self._pool.submit(one, s) for s in requests}
        return {s: f.result() for s, f in futures.items()}

    def _batch_size(self) -> int:
        if self.protocol != "openpi":
            return 1
        caps = self.metadata.get("capabilities")
        if isinstance(caps, dict) and caps.get("batch"):
            return max(1, int(caps.get("max_batch", 1)))
        return 1

    def _infer_batched(
        self, requests: dict[int, dict[str, Any]], batch: int
    ) -> dict[int, dict[str, Any] | RemotePolicyError]:
        if self._batch_transport is None:
            self._batch_transport = OpenpiTransport(self.address, self.timeout, self.api_key)
        state = _Slot(self._batch_transport, open=self._batch_transport._conn is not None)
        slots = sorted(requests)
        out: dict[int, dict[str, Any] | RemotePolicyError] = {}
        for i in range(0, len(slots), batch):
            part = slots[i : i + batch]
            start = time.perf_counter()
            call = functools.partial(
                self._batch_transport.request_batch, [requests[s] for s in part]
            )
            try:
                answers = self._with_retries(state, call)
            except RemotePolicyError as exc:
                out.update(dict.fromkeys(part, exc))
                continue
            elapsed = time.perf_counter() - start
            for s, answer in zip(part, answers, strict=True):
                if isinstance(answer, dict):
                    self._count(answer, elapsed / len(part))
                    out[s] = answer
                else:
                    out[s] = RemotePolicyError(answer)
        return out
