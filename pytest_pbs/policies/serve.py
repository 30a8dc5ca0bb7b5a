"""Serve a local policy over openpi's websocket protocol (what ``openpi serve_policy.py`` speaks).

``pytest-pbs serve PATH|MODULE:CALLABLE`` puts a LeRobot checkpoint or any policy behind
``ws://host:port`` for ``--pbs-policy``; the tests run the whole remote path on loopback with
it. Protocol (openpi-client 0.1.2, openpi's ``WebsocketPolicyServer``):

1. on connect the server sends one binary msgpack **metadata** map: the served policy's own
   ``metadata`` (openpi's clients read e.g. ``reset_pose`` from it), then what this server
   adds (``capabilities``: ``batch``, ``max_batch``, ``max_wait_ms``; the policy's
   ``observation_keys``);
2. each binary msgpack observation gets one binary msgpack answer with ``"actions"`` (an
   ``H x action_dim`` ``float32`` chunk) and ``"server_timing": {"infer_ms", "prev_total_ms"}``;
3. an exception is sent as a **text** frame (the traceback), then the connection is closed with
   code 1011;
4. ``GET /healthz`` answers 200, as openpi's server does.

Requests from all clients go through one queue: up to ``max_batch`` of them, gathered for at
most ``max_wait_ms``, run as one batch where the policy can (``infer_batch``), so several
pytest workers or machines share one model. A client that sees ``capabilities.batch`` may also
send several observations in one request (``{"__pbs_batch__": [obs, ...]}``, answered
``{"__pbs_batch__": [answer or {"error": traceback}, ...]}``); plain openpi clients never do.

Observations in openpi's LIBERO format (``observation/image``, ``observation/wrist_image``,
mirrored, 224 px) reach a policy trained on a scene's own camera keys under those keys
(un-mirrored and resized), or fail with a message naming the keys expected and arrived.
"""

from __future__ import annotations

import importlib
import logging
import os
import queue
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pytest_pbs.core.lifetime import long_lived_allocations
from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.policies.base import Observation, Policy
from pytest_pbs.policies.openpi_io import packb, unpackb
from pytest_pbs.policies.remote import BATCH_KEY
from pytest_pbs.policies.transport import resize_bilinear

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

#: openpi's LIBERO image keys, after :func:`from_openpi_observation`, in camera order.
_LIBERO_IMAGES = ("observation.images.image", "observation.images.wrist_image")


@runtime_checkable
class InferPolicy(Protocol):
    """openpi's policy interface: one observation in, a dict with ``"actions"`` out."""

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Answer one observation (server format) with ``{"actions": H x action_dim, ...}``."""
        ...


def from_openpi_observation(obs: Mapping[str, Any]) -> Observation:
    """openpi-style keys -> the scenes' LeRobot-style keys.

    ``observation/state`` -> ``observation.state``; ``observation/<name>`` holding an
    ``H x W x 3`` array -> ``observation.images.<name>``; ``prompt`` -> ``task``; other keys
    are kept as they are.
    """
    out: Observation = {}
    for key, value in obs.items():
        if key == "prompt":
            out["task"] = value
        elif key.startswith("observation/"):
            name = key.split("/", 1)[1]
            if isinstance(value, np.ndarray) and value.ndim == 3 and name != "state":
                out[f"observation.images.{name}"] = value
            else:
                out[f"observation.{name}"] = value
        else:
            out[key] = value
    return out


def _shape_of(value: Any) -> tuple[int, ...]:
    return tuple(np.asarray(value).shape)


def fit_observation(obs: Observation, input_shapes: Mapping[str, Sequence[int]]) -> Observation:
    """Give a policy the keys it was trained on (``input_shapes``: images as ``C, H, W``).

    Keys the policy reads that arrived as they are stay as they are. Camera keys it reads that
    did not arrive are filled, in order, from openpi's LIBERO images (``observation/image``,
    then ``observation/wrist_image``), un-mirrored (openpi's LIBERO client sends the upright
    image mirrored) and resized to the policy's ``H x W``.

    Raises
    ------
    PbsInputError
        If a key the policy reads is still missing, or a shape differs; the message lists the
        keys and shapes the policy expects and those that arrived.
    """
    out = dict(obs)
    visual = [k for k, s in input_shapes.items() if len(s) == 3]
    missing_cams = [k for k in visual if k not in out]
    sources = [k for k in _LIBERO_IMAGES if k in out and k not in input_shapes]
    for key, source in zip(missing_cams, sources, strict=False):
        image = np.asarray(out.pop(source))[:, ::-1]
        _, height, width = (int(n) for n in input_shapes[key])
        out[key] = resize_bilinear(np.ascontiguousarray(image), height, width)
    problems = []
    for key, shape in input_shapes.items():
        if key not in out:
            problems.append(f"{key} missing")
            continue
        got = _shape_of(out[key])
        if key in visual and len(got) == 3:
            got = (got[2], got[0], got[1])
        if got != tuple(int(n) for n in shape):
            problems.append(f"{key} is {got}, expected {tuple(shape)}")
    if problems:
        expected = {k: tuple(int(n) for n in s) for k, s in input_shapes.items()}
        arrived = {k: _shape_of(v) for k, v in sorted(obs.items()) if k != "task"}
        raise PbsInputError(
            "the served policy cannot read this observation: "
            + "; ".join(problems)
            + f". It expects {expected} (images as C, H, W); arrived (after openpi -> scene "
            f"key renaming): {arrived} (images as H, W, C)"
        )
    return out


class LocalPolicyInfer:
    """Wrap a plain :class:`Policy` as an openpi-style ``infer``.

    Parameters
    ----------
    policy
        The policy.
    chunk_size
        Actions per answer: ``select_action`` is called this many times on the observation
        (for an ACT-like policy with ``reset_each_request``, that is its own action chunk).
    reset_each_request
        Call ``policy.reset()`` before every answer (stateless serving, as openpi's servers
        are); otherwise only once per connection.
    convert
        Server observation -> what ``policy.select_action`` reads; default
        :func:`from_openpi_observation`, then :func:`fit_observation` when the policy
        declares ``input_shapes``.
    """

    def __init__(
        self,
        policy: Policy,
        chunk_size: int = 1,
        reset_each_request: bool = False,
        convert: Callable[[Mapping[str, Any]], Observation] | None = None,
    ) -> None:
        if chunk_size < 1:
            raise PbsInputError(f"chunk_size must be >= 1, got {chunk_size}")
        self.policy = policy
        self.chunk_size = int(chunk_size)
        self.reset_each_request = bool(reset_each_request)
        self.convert = convert or _default_convert(policy)
        own = getattr(policy, "metadata", None)
        self.metadata: dict[str, Any] = dict(own) if isinstance(own, Mapping) else {}

    def reset(self) -> None:
        """A new connection (episode stream) starts."""
        self.policy.reset()

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """``{"actions": chunk_size x action_dim}`` from the wrapped policy."""
        observation = self.convert(obs)
        if self.reset_each_request:
            self.policy.reset()
        actions = [
            np.asarray(self.policy.select_action(observation), dtype=np.float64).reshape(-1)
            for _ in range(self.chunk_size)
        ]
        return {"actions": np.stack(actions)}


def _default_convert(policy: Any) -> Callable[[Mapping[str, Any]], Observation]:
    shapes = getattr(policy, "input_shapes", None)
    if not isinstance(shapes, Mapping):
        return from_openpi_observation
    frozen = {str(k): tuple(int(n) for n in v) for k, v in shapes.items()}
    return lambda obs: fit_observation(from_openpi_observation(obs), frozen)


class LeRobotChunkInfer:
    """A LeRobot checkpoint as an openpi-style policy that batches: each answer is the
    policy's own action chunk (``n_action_steps`` actions), stateless, as openpi serves.

    Parameters
    ----------
    policy
        A :class:`~pytest_pbs.policies.lerobot_policy.LeRobotPolicy`.
    chunk_size
        Actions per answer; default the checkpoint's ``n_action_steps``.
    """

    def __init__(self, policy: Any, chunk_size: int | None = None) -> None:
        import torch

        self._torch = torch
        self.policy = policy
        config = policy.policy.config
        steps = int(getattr(config, "n_action_steps", 1) or 1)
        self.chunk_size = int(chunk_size or steps)
        self.input_shapes: dict[str, tuple[int, ...]] = dict(policy.input_shapes)
        self._chunked = hasattr(policy.policy, "predict_action_chunk")
        if not self._chunked and self.chunk_size != 1:
            raise PbsInputError(
                f"policy {policy.path!r} predicts no action chunks; serve it with chunk_size=1"
            )
        self.metadata: dict[str, Any] = {
            "policy_type": str(getattr(config, "type", "")),
            "action_dim": int(policy.action_dim),
            "action_horizon": self.chunk_size,
        }

    def _tensors(self, observations: list[Observation]) -> dict[str, Any]:
        torch = self._torch
        batch: dict[str, Any] = {}
        for key, shape in self.input_shapes.items():
            values = [np.asarray(o[key]) for o in observations]
            if len(shape) == 3:
                stacked = torch.from_numpy(np.ascontiguousarray(np.stack(values)))
                if stacked.shape[-1] in (1, 3, 4) and stacked.shape[1] not in (1, 3, 4):
                    stacked = stacked.permute(0, 3, 1, 2)
                tensor = stacked.to(torch.float32)
                if values[0].dtype == np.uint8:
                    tensor = tensor / 255.0
                batch[key] = tensor
            else:
                batch[key] = torch.from_numpy(np.stack(values).astype(np.float32))
        batch["task"] = [str(o.get("task", "")) for o in observations]
        return batch

    def infer_batch(self, observations: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """One forward pass for all ``observations`` (server format)."""
        torch = self._torch
        converted = [
            fit_observation(from_openpi_observation(o), self.input_shapes) for o in observations
        ]
        inner = self.policy.policy
        with torch.inference_mode():
            batch = self.policy.preprocessor(self._tensors(converted))
            inner.reset()
            if self._chunked:
                chunk = inner.predict_action_chunk(batch)[:, : self.chunk_size]
            else:
                chunk = inner.select_action(batch)[:, None]
            actions = self.policy.postprocessor(chunk)
        array = np.asarray(actions.to("cpu", torch.float32).numpy())
        return [{"actions": array[i]} for i in range(len(observations))]

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """One observation (a batch of one)."""
        return self.infer_batch([obs])[0]


class _Request:
    __slots__ = ("future", "obs")

    def __init__(self, obs: dict[str, Any]) -> None:
        self.obs = obs
        self.future: Future[dict[str, Any]] = Future()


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

    def submit(self, observations: list[dict[str, Any]]) -> list[Future[dict[str, Any]]]:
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


def _float32_answer(answer: dict[str, Any]) -> dict[str, Any]:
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
        metadata: Mapping[str, Any] | None = None,
        chunk_size: int = 1,
        max_batch: int = 1,
        max_wait_ms: float = 0.0,
    ) -> None:
        if isinstance(policy, InferPolicy):
            self.policy: InferPolicy = policy
        elif isinstance(policy, Policy):
            self.policy = LocalPolicyInfer(policy, chunk_size=chunk_size)
        else:
            raise PbsInputError(
                f"cannot serve {type(policy).__name__}: it has neither infer() nor "
                "reset()/select_action()"
            )
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise PbsInputError(f"max_batch must be an integer >= 1, got {max_batch!r}")
        if not max_wait_ms >= 0:
            raise PbsInputError(f"max_wait_ms must be >= 0, got {max_wait_ms!r}")
        self.host = host
        own = getattr(self.policy, "metadata", None)
        self.metadata: dict[str, Any] = dict(own) if isinstance(own, Mapping) else {}
        self.metadata.update(metadata or {})
        shapes = getattr(self.policy, "input_shapes", None) or getattr(
            getattr(self.policy, "policy", None), "input_shapes", None
        )
        if isinstance(shapes, Mapping):
            self.metadata.setdefault(
                "observation_keys", {str(k): [int(n) for n in v] for k, v in shapes.items()}
            )
        self.metadata["capabilities"] = {
            "batch": True,
            "max_batch": int(max_batch),
            "max_wait_ms": float(max_wait_ms),
            "infer_batch": callable(getattr(self.policy, "infer_batch", None)),
        }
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
            max_size=None,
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
    def _health(connection: Any, request: Any) -> Any:
        if request.path == "/healthz":
            from http import HTTPStatus

            return connection.respond(HTTPStatus.OK, "OK\n")
        return None

    def _answer(self, observations: list[dict[str, Any]]) -> list[dict[str, Any] | Exception]:
        t0 = time.perf_counter()
        futures = self._batcher.submit(observations)
        out: list[dict[str, Any] | Exception] = []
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

    def _handle(self, conn: Any) -> None:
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
                return
            start = time.perf_counter()
            try:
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
                    answers = self._answer(items)
                    reply: dict[str, Any] = {
                        BATCH_KEY: [
                            a if isinstance(a, dict) else {"error": _format(a)} for a in answers
                        ]
                    }
                else:
                    (answer,) = self._answer([obs])
                    if isinstance(answer, Exception):
                        raise answer
                    reply = answer
                    if prev_total_ms is not None:
                        reply["server_timing"]["prev_total_ms"] = prev_total_ms
                conn.send(packb(reply))
            except ConnectionClosed:
                return
            except Exception as exc:
                _log.info("policy server: inference failed: %s", exc)
                try:
                    conn.send(_format(exc))
                    conn.close(
                        code=1011,
                        reason="Internal server error. Traceback included in previous frame.",
                    )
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


def _format(exc: BaseException) -> str:
    return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))


def load_served_policy(
    spec: str,
    device: str = "cpu",
    chunk_size: int | None = None,
    num_threads: int | None = None,
) -> InferPolicy | Policy:
    """What ``pytest-pbs serve`` serves: a LeRobot checkpoint folder (``PATH``) or the return
    value of ``MODULE:CALLABLE`` (an openpi-style or plain policy).

    Raises
    ------
    PbsInputError
        If ``spec`` is neither an existing folder nor an importable ``MODULE:CALLABLE``.
    """
    if os.path.isdir(spec) or spec.startswith("lerobot:"):
        from pytest_pbs.policies.lerobot_policy import load_policy

        with long_lived_allocations():  # kept until the server stops
            loaded = load_policy(spec, device=device, num_threads=num_threads)
        return LeRobotChunkInfer(loaded, chunk_size)
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        hint = " (no such folder)" if not Path(spec).exists() else ""
        raise PbsInputError(
            f"policy {spec!r}{hint}: expected a LeRobot checkpoint folder or MODULE:CALLABLE"
        )
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise PbsInputError(f"policy {spec!r}: cannot import it ({exc})") from None
    with long_lived_allocations():
        policy = factory()
    if (
        chunk_size is not None
        and isinstance(policy, Policy)
        and not isinstance(policy, InferPolicy)
    ):
        return LocalPolicyInfer(policy, chunk_size=chunk_size)
    return policy  # type: ignore[no-any-return]
