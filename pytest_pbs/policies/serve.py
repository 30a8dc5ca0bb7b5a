"""Serve a local policy over openpi's websocket protocol (what ``openpi serve_policy.py`` speaks).

``pytest-pbs serve PATH|MODULE:CALLABLE`` puts a LeRobot checkpoint or any policy behind
``ws://host:port`` for ``--pbs-policy``; the tests run the whole remote path on loopback with
it. Protocol (openpi-client 0.1.2, openpi's ``WebsocketPolicyServer``):

1. on connect the server sends one binary msgpack **metadata** map: the served policy's own
   ``metadata`` (openpi's clients read e.g. ``reset_pose`` from it), then what this server
   adds (``capabilities``: ``batch``, ``max_batch``, ``max_wait_ms``, ``seed``; the policy's
   ``observation_keys``);
2. each binary msgpack observation gets one binary msgpack answer with ``"actions"`` (an
   ``H x action_dim`` ``float32`` chunk) and ``"server_timing": {"infer_ms", "prev_total_ms"}``;
3. an exception is sent as a **text** frame, then the connection is closed with code 1011
   (openpi sends its traceback there; this server sends one line, the exception's type and
   message with absolute paths cut, and logs the traceback: :mod:`.serve_safety`);
4. ``GET /healthz`` answers 200, as openpi's server does.

Requests from all clients go through one queue: up to ``max_batch`` of them, gathered for at
most ``max_wait_ms``, run as one batch where the policy can (``infer_batch``), so several
pytest workers or machines share one model. A client that sees ``capabilities.batch`` may also
send several observations in one request (``{"__pbs_batch__": [obs, ...]}``, answered
``{"__pbs_batch__": [answer or {"error": traceback}, ...]}``); plain openpi clients never do.
Where ``capabilities.seed`` is true (a LeRobot checkpoint), an observation may carry
``"__pbs_seed__": [seed, chunk index]``: its chunk then samples what that chunk of an episode
seeded ``seed`` samples in-process.

Frames are bounded by what an observation of the served policy needs (``max_frame_bytes``,
default :func:`~.serve_safety.frame_limit`). The server binds 127.0.0.1 unless told otherwise
and has no authentication: whoever reaches its port can run inferences.

What is served (openpi's ``infer`` over a plain policy or a LeRobot checkpoint) and the
observation conversion live in :mod:`.served`.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Future
from typing import TYPE_CHECKING

import numpy as np

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.policies.base import Policy
from pytest_pbs.policies.remote.openpi import BATCH_KEY
from pytest_pbs.policies.remote.openpi_wire import packb, unpackb
from pytest_pbs.policies.serve_safety import client_error, frame_limit
from pytest_pbs.policies.served import (
    InferPolicy,
    LeRobotChunkInfer,
    LocalPolicyInfer,
    fit_observation,
    from_openpi_observation,
    load_served_policy,
)

if TYPE_CHECKING:  # pragma: no cover
    from websockets.http11 import Request, Response
    from websockets.sync.server import ServerConnection

__all__ = [
    "InferPolicy",
    "LeRobotChunkInfer",
    "LocalPolicyInfer",
    "OpenpiPolicyServer",
    "fit_observation",
    "from_openpi_observation",
    "load_served_policy",
]

_log = logging.getLogger(__name__)


class _Request:
    __slots__ = ("future", "obs")

    def __init__(self, obs: dict[str, object]) -> None:
        self.obs = obs
        self.future: Future[dict[str, object]] = Future()


class _Batcher:
    """One thread that runs the policy: up to ``max_batch`` queued requests, gathered for at
    most ``max_wait_ms`` after the first, in one ``infer_batch`` call where the policy has it
    (with ``max_batch`` 1, each request runs in its caller's thread, one at a time)."""

    def __init__(self, policy: InferPolicy, max_batch: int, max_wait_ms: float) -> None:
        self.policy = policy
        self.max_batch = max_batch
        self.max_wait = max_wait_ms / 1000.0
        self.batches = 0
        self.batched_requests = 0
        self._inline = threading.Lock()
        self._queue: queue.Queue[_Request | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="pbs-serve-batcher", daemon=True)
        self._thread.start()

    def submit(self, observations: list[dict[str, object]]) -> list[Future[dict[str, object]]]:
        requests = [_Request(o) for o in observations]
        if self.max_batch == 1:
            # Nothing to gather: run in the caller's thread (one thread hand-off less per
            # request), one request at a time.
            with self._inline:
                self.batches += len(requests)
                self.batched_requests += len(requests)
                for request in requests:
                    try:
                        request.future.set_result(dict(self.policy.infer(request.obs)))
                    except Exception as exc:
                        request.future.set_exception(exc)
            return [r.future for r in requests]
        for request in requests:
            self._queue.put(request)
        return [r.future for r in requests]

    def stop(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=5)

    def _gather(self, first: _Request) -> tuple[list[_Request], bool]:
        batch = [first]
        deadline = time.monotonic() + self.max_wait
        while len(batch) < self.max_batch:
            try:
                left = deadline - time.monotonic()
                item = self._queue.get(timeout=left) if left > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if item is None:
                return batch, True
            batch.append(item)
        return batch, False

    def _run(self) -> None:
        infer_batch = getattr(self.policy, "infer_batch", None)
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch, stop = self._gather(first)
            self.batches += 1
            self.batched_requests += len(batch)
            if callable(infer_batch) and len(batch) > 1:
                try:
                    answers = infer_batch([r.obs for r in batch])
                    for request, answer in zip(batch, answers, strict=True):
                        request.future.set_result(dict(answer))
                    batch = []
                except Exception:
                    _log.info("batched inference failed; answering its requests one by one")
            for request in batch:
                try:
                    request.future.set_result(dict(self.policy.infer(request.obs)))
                except Exception as exc:
                    request.future.set_exception(exc)
            if stop:
                return


def _as_infer_policy(policy: InferPolicy | Policy, chunk_size: int) -> InferPolicy:
    if isinstance(policy, InferPolicy):
        return policy
    if isinstance(policy, Policy):
        return LocalPolicyInfer(policy, chunk_size=chunk_size)
    raise PbsInputError(
        f"cannot serve {type(policy).__name__}: it has neither infer() nor reset()/select_action()"
    )


def _metadata(
    policy: InferPolicy,
    extra: Mapping[str, object] | None,
    shapes: Mapping[str, Sequence[int]] | None,
    max_batch: int,
    max_wait_ms: float,
) -> dict[str, object]:
    """The first frame: the policy's own metadata, ``extra``, what this server adds."""
    own = getattr(policy, "metadata", None)
    metadata: dict[str, object] = dict(own) if isinstance(own, Mapping) else {}
    metadata.update(extra or {})
    if shapes is not None:
        metadata.setdefault(
            "observation_keys", {str(k): [int(n) for n in v] for k, v in shapes.items()}
        )
    metadata["capabilities"] = {
        "batch": True,
        "max_batch": int(max_batch),
        "max_wait_ms": float(max_wait_ms),
        "infer_batch": callable(getattr(policy, "infer_batch", None)),
        "seed": getattr(policy, "takes_seed", False) is True,
    }
    return metadata


def _float32_answer(answer: Mapping[str, object]) -> dict[str, object]:
    out = dict(answer)
    if "actions" in out:
        out["actions"] = np.asarray(out["actions"], dtype=np.float32)
    return out


class OpenpiPolicyServer:
    """A websocket server speaking openpi's protocol, serving one policy to many clients.

    Parameters
    ----------
    policy
        An openpi-style policy (``infer``, optionally ``infer_batch`` and ``metadata``) or a
        plain :class:`Policy` (wrapped with :class:`LocalPolicyInfer` and ``chunk_size``).
    host, port
        Where to listen (loopback unless told otherwise); port 0 picks a free one
        (see :attr:`port`).
    metadata
        Added to the policy's own ``metadata`` in the first frame sent to every client.
    chunk_size
        Only for a plain :class:`Policy`: actions per answer.
    max_batch
        Most requests run as one batch (1: one at a time).
    max_wait_ms
        How long the first request of a batch waits for others.
    max_frame_bytes
        The largest frame read from a client; default what ``max_batch`` observations of the
        policy need (:func:`~.serve_safety.frame_limit`).

    Examples
    --------
    >>> with OpenpiPolicyServer(my_policy) as server:        # doctest: +SKIP
    ...     client = RemotePolicy(server.uri)
    """

    def __init__(
        self,
        policy: InferPolicy | Policy,
        host: str = "127.0.0.1",
        port: int = 0,
        metadata: Mapping[str, object] | None = None,
        chunk_size: int = 1,
        max_batch: int = 1,
        max_wait_ms: float = 0.0,
        max_frame_bytes: int | None = None,
    ) -> None:
        self.policy = _as_infer_policy(policy, chunk_size)
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise PbsInputError(f"max_batch must be an integer >= 1, got {max_batch!r}")
        if not max_wait_ms >= 0:
            raise PbsInputError(f"max_wait_ms must be >= 0, got {max_wait_ms!r}")
        shapes = getattr(self.policy, "input_shapes", None) or getattr(
            getattr(self.policy, "policy", None), "input_shapes", None
        )
        shapes = shapes if isinstance(shapes, Mapping) else None
        limit = frame_limit(shapes, max_batch) if max_frame_bytes is None else max_frame_bytes
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
            raise PbsInputError(f"max_frame_bytes must be an integer >= 1, got {limit!r}")
        self.host = host
        self.max_batch = max_batch
        self.max_frame_bytes = limit
        self.metadata = _metadata(self.policy, metadata, shapes, max_batch, max_wait_ms)
        self.requests = 0
        self.infer_time = 0.0
        self._count_lock = threading.Lock()
        try:
            from websockets.sync.server import serve
        except ModuleNotFoundError as exc:
            raise PbsMissingExtraError("websockets", extra="remote") from exc
        self._batcher = _Batcher(self.policy, max_batch, max_wait_ms)
        self._server = serve(
            self._handle,
            host,
            port,
            compression=None,
            max_size=limit,
            process_request=self._health,
            ping_interval=None,
        )
        self.port = int(self._server.socket.getsockname()[1])
        self._thread: threading.Thread | None = None

    @property
    def uri(self) -> str:
        """``ws://host:port`` of this server."""
        return f"ws://{self.host}:{self.port}"

    @property
    def batches(self) -> int:
        """Policy calls made (each for one batch of requests)."""
        return self._batcher.batches

    @staticmethod
    def _health(connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            from http import HTTPStatus

            return connection.respond(HTTPStatus.OK, "OK\n")
        return None

    def _answer(self, observations: list[dict[str, object]]) -> list[dict[str, object] | Exception]:
        t0 = time.perf_counter()
        futures = self._batcher.submit(observations)
        out: list[dict[str, object] | Exception] = []
        for future in futures:
            exc = future.exception()
            out.append(exc if isinstance(exc, Exception) else _float32_answer(future.result()))
        infer_s = time.perf_counter() - t0
        with self._count_lock:
            self.requests += len(observations)
            self.infer_time += infer_s
        for answer in out:
            if isinstance(answer, dict):
                answer["server_timing"] = {"infer_ms": infer_s * 1000.0}
        return out

    def _reply(self, message: bytes | str, prev_total_ms: float | None) -> dict[str, object]:
        """The answer to one client frame (raises for a request out of protocol or failed)."""
        if isinstance(message, str):
            raise PbsInputError(
                "received a text frame; openpi clients send binary msgpack observations"
            )
        obs = unpackb(message)
        if not isinstance(obs, dict):
            raise PbsInputError(f"observation must be a map, got {type(obs).__name__}")
        if BATCH_KEY in obs:
            items = obs[BATCH_KEY]
            if not isinstance(items, list) or not all(isinstance(o, dict) for o in items):
                raise PbsInputError(f"{BATCH_KEY} must be a list of observation maps")
            if len(items) > self.max_batch:
                raise PbsInputError(
                    f"a batch of {len(items)} observations; this server takes at most "
                    f"max_batch={self.max_batch} per request"
                )
            answers = self._answer(items)
            return {
                BATCH_KEY: [
                    a if isinstance(a, dict) else {"error": self._failed(a)} for a in answers
                ]
            }
        (answer,) = self._answer([obs])
        if isinstance(answer, Exception):
            raise answer
        if prev_total_ms is not None:
            timing = answer["server_timing"]
            assert isinstance(timing, dict)  # set by _answer
            timing["prev_total_ms"] = prev_total_ms
        return answer

    @staticmethod
    def _failed(exc: BaseException) -> str:
        """Log ``exc`` with its traceback; what the client is told of it."""
        _log.warning("policy server: inference failed", exc_info=exc)
        return client_error(exc)

    def _handle(self, conn: ServerConnection) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            conn.send(packb(self.metadata))
        except ConnectionClosed:
            return
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            reset()
        prev_total_ms: float | None = None
        while True:
            try:
                message = conn.recv()
            except ConnectionClosed:
                return  # closed, or a frame over max_frame_bytes (code 1009)
            start = time.perf_counter()
            try:
                conn.send(packb(self._reply(message, prev_total_ms)))
            except ConnectionClosed:
                return
            except Exception as exc:
                try:
                    conn.send(self._failed(exc))
                    conn.close(code=1011, reason="Internal server error (see the previous frame).")
                except ConnectionClosed:
                    pass
                return
            prev_total_ms = (time.perf_counter() - start) * 1000.0

    def start(self) -> OpenpiPolicyServer:
        """Serve in a background daemon thread; returns ``self``."""
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._server.serve_forever, name="pbs-openpi-server", daemon=True
            )
            self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve in this thread until :meth:`stop` (or Ctrl-C)."""
        self._server.serve_forever()

    def stop(self) -> None:
        """Stop listening, close all connections, stop the batcher."""
        self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self._batcher.stop()

    def __enter__(self) -> OpenpiPolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
