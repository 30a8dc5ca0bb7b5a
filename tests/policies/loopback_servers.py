"""Test doubles: loopback stand-ins of the vla-eval and OpenVLA-OFT servers, and small
deterministic policies to serve.

Written from the protocols (vla-eval 0.8.0's ``hello`` / ``episode_start`` / ``observation`` ->
``action`` / ``episode_end`` / ``error`` frames; OpenVLA-OFT's ``POST /act`` with json-numpy
arrays answering a chunk, or ``"error"``), not from pytest-pbs's client: the frames here are
packed with msgpack directly, so a codec bug on the client side is not mirrored here. They bind
127.0.0.1 only.
"""

from __future__ import annotations

import io
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, ClassVar

import msgpack
import numpy as np

#: A model: one observation (as its protocol delivers it) -> an H x D action chunk.
Model = Callable[[dict[str, Any]], np.ndarray]


# ---------------------------------------------------------------------- policies to serve
class loopback_counting_model:
    """Action ``i`` of chunk ``r`` is ``[r, i, state[0], 0, ...]`` (``dim`` values), so a test
    can tell which chunk and which step an action came from; ``fail_on`` as the instruction
    raises inside the server."""

    def __init__(self, chunk: int = 8, dim: int = 7, fail_on: str = "explode") -> None:
        self.chunk = chunk
        self.dim = dim
        self.fail_on = fail_on
        self.requests = 0
        self.seen: list[dict[str, Any]] = []
        self._lock = threading.Lock()

    def __call__(self, obs: dict[str, Any], state: np.ndarray, task: str) -> np.ndarray:
        if task == self.fail_on:
            raise ValueError("synthetic model failure")
        with self._lock:
            self.seen.append(obs)
            actions = np.zeros((self.chunk, self.dim))
            actions[:, 0] = self.requests
            actions[:, 1] = np.arange(self.chunk)
            actions[:, 2] = float(np.asarray(state).reshape(-1)[0])
            self.requests += 1
        return actions


def scene_policy_model(policy: Any, chunk: int) -> Callable[[dict[str, Any]], np.ndarray]:
    """A plain policy (``reset``/``select_action`` on scene observations) as a chunk model:
    reset, then ``chunk`` actions for the one observation (a LeRobot ACT's own chunk)."""
    lock = threading.Lock()

    def model(scene_obs: dict[str, Any]) -> np.ndarray:
        with lock:
            policy.reset()
            return np.stack(
                [np.asarray(policy.select_action(scene_obs), float) for _ in range(chunk)]
            )

    return model


def _resize(image: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    if image.shape[:2] == (size, size):
        return image
    pil = Image.fromarray(np.ascontiguousarray(image))
    return np.array(pil.resize((size, size), resample=Image.Resampling.BILINEAR))


# ---------------------------------------------------------------------- vla-eval
def _vla_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return {
            "__ndarray__": True,
            "data": obj.tobytes(),
            "dtype": obj.dtype.str,
            "shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(type(obj).__name__)


def _vla_hook(obj: dict[Any, Any]) -> Any:
    if "__image__" in obj:
        from PIL import Image

        assert obj["format"] == "png", obj["format"]
        image = np.array(Image.open(io.BytesIO(obj["data"])))
        return image if image.ndim == 3 else image[:, :, None]
    if "__ndarray__" in obj:
        return np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
    return obj


def vla_frame(kind: str, payload: dict[str, Any], seq: int) -> bytes:
    """A vla-eval frame, packed as the protocol says (msgpack, text keys)."""
    return msgpack.packb(
        {"type": kind, "payload": payload, "seq": seq, "timestamp": time.time()},
        default=_vla_default,
        use_bin_type=True,
    )


def read_vla_frame(data: bytes) -> dict[str, Any]:
    """A vla-eval frame as a plain map."""
    frame: dict[str, Any] = msgpack.unpackb(data, object_hook=_vla_hook, raw=False)
    return frame


class loopback_vla_eval_server:
    """A vla-eval model server on 127.0.0.1: ``hello`` reply with capabilities and specs, a
    per-session action-chunk buffer emptied on ``episode_start``, one ``action`` per
    ``observation`` with its seq, ``error`` frames for model failures (connection kept).

    ``model(obs, state, task)`` gets the observation payload, its state and instruction.
    ``drop_after`` closes every connection after that many observations (to test reconnects).
    ``stale_every`` (seconds): answer each observation with nothing but ``action`` frames of
    the previous seq, one every that many seconds, for ever (a server stuck behind).
    """

    def __init__(
        self,
        model: Callable[[dict[str, Any], np.ndarray, str], np.ndarray],
        protocol_version: int = 1,
        drop_after: int | None = None,
        stale_every: float | None = None,
    ) -> None:
        from websockets.sync.server import serve

        self.model = model
        self.protocol_version = protocol_version
        self.drop_after = drop_after
        self.stale_every = stale_every
        self.stale_sent = 0
        self._stopped = threading.Event()
        self.frames: list[tuple[str, dict[str, Any]]] = []
        self.connections = 0
        self.observations = 0
        self._lock = threading.Lock()
        self._server = serve(self._handle, "127.0.0.1", 0, compression=None, max_size=None)
        self.port = int(self._server.socket.getsockname()[1])
        self.uri = f"vla-eval://127.0.0.1:{self.port}"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def _handle(self, conn: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        with self._lock:
            self.connections += 1
        buffer: deque[np.ndarray] = deque()
        seen_here = 0
        try:
            for raw in conn:
                frame = read_vla_frame(raw)
                kind, payload, seq = frame["type"], frame["payload"], frame["seq"]
                with self._lock:
                    self.frames.append((kind, payload))
                if kind == "hello":
                    reply = {
                        "harness_version": "loopback",
                        "protocol_version": self.protocol_version,
                        "model_server": "loopback_vla_eval_server",
                        "capabilities": {},
                        "observation_spec": {
                            "image": {"name": "image", "dims": 0, "format": "rgb_hwc_uint8"}
                        },
                    }
                    conn.send(vla_frame("hello", reply, seq))
                elif kind == "episode_start":
                    buffer.clear()
                elif kind == "observation":
                    seen_here += 1
                    with self._lock:
                        self.observations += 1
                    if self.drop_after is not None and seen_here > self.drop_after:
                        conn.close()
                        return
                    if self.stale_every is not None:
                        self._flood_stale(conn, seq)
                        return
                    try:
                        if not buffer:
                            state = np.asarray(payload.get("states", payload.get("state")))
                            buffer.extend(
                                self.model(payload, state, str(payload["task_description"]))
                            )
                        action = np.asarray(buffer.popleft(), dtype=np.float32)
                        conn.send(vla_frame("action", {"actions": action}, seq))
                    except Exception as exc:
                        error = {"error": f"observation_failed: {type(exc).__name__}: {exc}"}
                        conn.send(vla_frame("error", error, seq))
        except ConnectionClosed:
            return

    def _flood_stale(self, conn: Any, seq: int) -> None:
        from websockets.exceptions import ConnectionClosed

        stale = vla_frame("action", {"actions": np.zeros(7, dtype=np.float32)}, seq - 1)
        assert self.stale_every is not None
        while not self._stopped.wait(self.stale_every):
            try:
                conn.send(stale)
            except ConnectionClosed:
                return
            with self._lock:
                self.stale_sent += 1

    def stop(self) -> None:
        self._stopped.set()
        self._server.shutdown()
        self._thread.join(timeout=5)

    def __enter__(self) -> loopback_vla_eval_server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---------------------------------------------------------------------- openpi
def _openpi_default(obj: Any) -> Any:
    """openpi-client's msgpack_numpy encoding of an array (bin keys)."""
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": obj.tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    raise TypeError(type(obj).__name__)


def _openpi_hook(obj: dict[Any, Any]) -> Any:
    if b"__ndarray__" in obj:
        return np.frombuffer(obj[b"data"], dtype=np.dtype(obj[b"dtype"])).reshape(obj[b"shape"])
    return obj


class loopback_openpi_server:
    """An openpi websocket server on 127.0.0.1 whose answers the test writes: the metadata
    frame first, then ``answer(observation)`` (any map, packed as openpi's msgpack_numpy
    does, malformed on purpose where the test wants it) for each observation."""

    def __init__(
        self, answer: Callable[[dict[str, Any]], Any], metadata: dict[str, Any] | None = None
    ) -> None:
        from websockets.sync.server import serve

        self.answer = answer
        self.metadata = metadata or {}
        self._server = serve(self._handle, "127.0.0.1", 0, compression=None, max_size=None)
        self.port = int(self._server.socket.getsockname()[1])
        self.uri = f"ws://127.0.0.1:{self.port}"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def _handle(self, conn: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            conn.send(msgpack.packb(self.metadata, default=_openpi_default, use_bin_type=True))
            for raw in conn:
                obs = msgpack.unpackb(raw, object_hook=_openpi_hook, raw=False)
                reply = self.answer(obs)
                conn.send(msgpack.packb(reply, default=_openpi_default, use_bin_type=True))
        except ConnectionClosed:
            return

    def stop(self) -> None:
        self._server.shutdown()
        self._thread.join(timeout=5)

    def __enter__(self) -> loopback_openpi_server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---------------------------------------------------------------------- OpenVLA-OFT
class loopback_oft_server:
    """An OpenVLA-OFT ``/act`` server on 127.0.0.1 (HTTP/1.1 keep-alive): json-numpy request
    in, the chunk out as a list of json-numpy arrays (what FastAPI's ``JSONResponse`` of
    ``get_action``'s list gives under ``json_numpy.patch()``), ``"error"`` on a failure.

    ``model(obs, state, task)`` gets the decoded request, its state and instruction.
    A ``{"encoded": ...}`` request is answered double-encoded, as OFT does (a JSON string).
    ``drop_every`` closes the connection, unannounced, after every that many answers (to test
    reconnects).
    """

    def __init__(
        self,
        model: Callable[[dict[str, Any], np.ndarray, str], np.ndarray],
        drop_every: int | None = None,
    ) -> None:
        import json_numpy

        self.model = model
        self.drop_every = drop_every
        self.requests: list[dict[str, Any]] = []
        self.connections = 0
        outer = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: Any) -> None:
                pass

            def setup(self) -> None:
                super().setup()
                outer.connections += 1

            def do_POST(self) -> None:
                if self.path != "/act":
                    self._send(404, b'{"detail":"Not Found"}')
                    return
                body = self.rfile.read(int(self.headers["Content-Length"]))
                payload = json_numpy.loads(body)
                double = "encoded" in payload
                if double:
                    payload = json_numpy.loads(payload["encoded"])
                outer.requests.append(payload)
                try:
                    chunk = outer.model(
                        payload, np.asarray(payload["state"]), str(payload["instruction"])
                    )
                    actions = [np.asarray(a, dtype=np.float32) for a in chunk]
                    text = json_numpy.dumps(json_numpy.dumps(actions) if double else actions)
                except Exception:
                    text = json.dumps("error")
                self._send(200, text.encode())
                if outer.drop_every and len(outer.requests) % outer.drop_every == 0:
                    self.close_connection = True  # no "Connection: close": the client finds out

            def _send(self, status: int, data: bytes) -> None:
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self.port = int(self._server.server_address[1])
        self.uri = f"http://127.0.0.1:{self.port}/act"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> loopback_oft_server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class loopback_trickling_oft_server:
    """An OpenVLA-OFT ``/act`` stand-in that reads the request, then answers a valid chunk one
    byte every ``every`` seconds (headers included): no single read waits long, the whole
    answer takes minutes."""

    def __init__(self, every: float = 0.5) -> None:
        import socket

        self.every = every
        self.bytes_sent = 0
        self._stopped = threading.Event()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._listener.getsockname()[1])
        self.uri = f"http://127.0.0.1:{self.port}/act"
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        self._listener.settimeout(0.2)
        while not self._stopped.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            with conn:
                self._trickle(conn)

    def _trickle(self, conn: Any) -> None:
        import json_numpy

        data = b""
        while b"\r\n\r\n" not in data:
            data += conn.recv(65536)
        head, _, body = data.partition(b"\r\n\r\n")
        length = int(
            next(h for h in head.split(b"\r\n") if h.lower().startswith(b"content-length")).split(
                b":"
            )[1]
        )
        while len(body) < length:
            body += conn.recv(65536)
        answer = json_numpy.dumps([np.zeros(7, dtype=np.float32)] * 8).encode()
        reply = (
            b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
            + f"Content-Length: {len(answer)}\r\n\r\n".encode()
            + answer
        )
        for i in range(len(reply)):
            if self._stopped.wait(self.every):
                return
            try:
                conn.sendall(reply[i : i + 1])
            except OSError:
                return
            self.bytes_sent += 1

    def stop(self) -> None:
        self._stopped.set()
        self._thread.join(timeout=5)
        self._listener.close()

    def __enter__(self) -> loopback_trickling_oft_server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---------------------------------------------------------------------- the bundled example
def tabletop_vla_eval_model(
    chunk_model: Callable[[dict[str, Any]], np.ndarray],
) -> Callable[[dict[str, Any], np.ndarray, str], np.ndarray]:
    """vla-eval payload of the tabletop (``images.front``, ``states``) -> scene observation."""

    def model(payload: dict[str, Any], state: np.ndarray, task: str) -> np.ndarray:
        scene_obs = {
            "observation.images.front": np.asarray(payload["images"]["front"]),
            "observation.state": np.asarray(state, dtype=np.float32),
            "task": task,
        }
        return chunk_model(scene_obs)

    return model


def tabletop_oft_model(
    chunk_model: Callable[[dict[str, Any]], np.ndarray], image_size: int
) -> Callable[[dict[str, Any], np.ndarray, str], np.ndarray]:
    """OFT request of the tabletop (``full_image`` 224 px) -> scene observation; the gripper
    answered in OFT's convention (``[0, 1]``, 1 = open), which the client maps back."""

    def model(payload: dict[str, Any], state: np.ndarray, task: str) -> np.ndarray:
        scene_obs = {
            "observation.images.front": _resize(np.asarray(payload["full_image"]), image_size),
            "observation.state": np.asarray(state, dtype=np.float32),
            "task": task,
        }
        chunk = np.array(chunk_model(scene_obs), dtype=np.float64)
        chunk[:, -1] = (1.0 - chunk[:, -1]) / 2.0
        return chunk

    return model


class loopback_openpi_infer:
    """An openpi-style policy (``infer``, ``metadata``) for ``pytest-pbs serve MODULE:CALLABLE``:
    a 4 x 7 chunk whose first value counts requests."""

    metadata: ClassVar = {"reset_pose": [0.0, 0.1, 0.2]}

    def __init__(self) -> None:
        self.requests = 0

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        actions = np.zeros((4, 7))
        actions[:, 0] = self.requests
        self.requests += 1
        return {"actions": actions}


def _serve_bundled(kind: str, checkpoint: str) -> None:
    """``python loopback_servers.py vla-eval|oft CHECKPOINT``: serve a LeRobot checkpoint of the
    tabletop behind a stand-in, in a process of its own (torch stays out of the test process:
    importing torchvision after MuJoCo's EGL renderer has crashed a process), until killed."""
    import signal

    from pytest_pbs.policies.lerobot import load_policy

    chunks = scene_policy_model(load_policy(checkpoint, num_threads=1), chunk=10)
    server: loopback_vla_eval_server | loopback_oft_server
    if kind == "vla-eval":
        server = loopback_vla_eval_server(tabletop_vla_eval_model(chunks))
    else:
        server = loopback_oft_server(tabletop_oft_model(chunks, image_size=64))
    print(f"serving at {server.uri}", flush=True)
    signal.sigwait({signal.SIGTERM, signal.SIGINT})
    server.stop()


if __name__ == "__main__":
    import signal
    import sys

    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
    _serve_bundled(sys.argv[1], sys.argv[2])
