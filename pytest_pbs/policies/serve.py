"""Serve a local policy over openpi's websocket protocol (what ``openpi serve_policy.py`` speaks).

Used by the tests (the whole remote path runs on loopback, no GPU) and useful on its own: put a
LeRobot checkpoint or any :class:`~pytest_pbs.policies.base.Policy` behind ``ws://host:port``
and point ``--pbs-policy`` at it. Protocol (openpi-client 0.1.2):

1. on connect the server sends one binary msgpack **metadata** map;
2. each binary msgpack observation gets one binary msgpack answer with ``"actions"``
   (an ``H x action_dim`` chunk) and ``"server_timing": {"infer_ms", "prev_total_ms"}``;
3. an exception is sent as a **text** frame (the traceback), then the connection is closed with
   code 1011, as openpi's ``WebsocketPolicyServer`` does.

The policy is either *openpi-style* (an ``infer(observation: dict) -> dict`` method, observation
in the server's own format) or a plain :class:`Policy`, wrapped by :class:`LocalPolicyInfer`.

Command line::

    python -m pytest_pbs.policies.serve --policy mypkg.policies:make_policy --port 8000
"""

from __future__ import annotations

import argparse
import importlib
import logging
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.policies.base import Observation, Policy
from pytest_pbs.policies.openpi_io import packb, unpackb

__all__ = [
    "InferPolicy",
    "LocalPolicyInfer",
    "OpenpiPolicyServer",
    "from_openpi_observation",
    "main",
]

_log = logging.getLogger(__name__)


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
        :func:`from_openpi_observation`.
    """

    def __init__(
        self,
        policy: Policy,
        chunk_size: int = 1,
        reset_each_request: bool = False,
        convert: Callable[[Mapping[str, Any]], Observation] = from_openpi_observation,
    ) -> None:
        if chunk_size < 1:
            raise PbsInputError(f"chunk_size must be >= 1, got {chunk_size}")
        self.policy = policy
        self.chunk_size = int(chunk_size)
        self.reset_each_request = bool(reset_each_request)
        self.convert = convert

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


class OpenpiPolicyServer:
    """A websocket server speaking openpi's protocol, serving one policy (thread per client).

    Parameters
    ----------
    policy
        An openpi-style policy (``infer``) or a plain :class:`Policy` (wrapped with
        :class:`LocalPolicyInfer` and ``chunk_size``).
    host, port
        Where to listen; port 0 picks a free one (see :attr:`port`).
    metadata
        The first frame sent to every client.
    chunk_size
        Only for a plain :class:`Policy`: actions per answer.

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
        self.host = host
        self.metadata = dict(metadata or {})
        self.requests = 0
        self.infer_time = 0.0
        self._lock = threading.Lock()
        try:
            from websockets.sync.server import serve
        except ModuleNotFoundError as exc:
            raise PbsMissingExtraError("websockets", extra="remote") from exc
        self._server = serve(self._handle, host, port, compression=None, max_size=None)
        self.port = int(self._server.socket.getsockname()[1])
        self._thread: threading.Thread | None = None

    @property
    def uri(self) -> str:
        """``ws://host:port`` of this server."""
        return f"ws://{self.host}:{self.port}"

    def _handle(self, conn: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        conn.send(packb(self.metadata))
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            with self._lock:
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
                t0 = time.perf_counter()
                with self._lock:  # one policy, possibly several clients
                    answer = dict(self.policy.infer(obs))
                infer_s = time.perf_counter() - t0
                timing: dict[str, float] = {"infer_ms": infer_s * 1000.0}
                if prev_total_ms is not None:
                    timing["prev_total_ms"] = prev_total_ms
                answer["server_timing"] = timing
                conn.send(packb(answer))
                self.requests += 1
                self.infer_time += infer_s
            except ConnectionClosed:
                return
            except Exception:
                _log.exception("policy server: inference failed")
                try:
                    conn.send(traceback.format_exc())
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
        """Stop listening and close all connections."""
        self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def __enter__(self) -> OpenpiPolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _load_factory(spec: str) -> Any:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise PbsInputError(f"--policy must be MODULE:CALLABLE, got {spec!r}")
    return getattr(importlib.import_module(module_name), attr)()


def main(argv: list[str] | None = None) -> int:
    """``python -m pytest_pbs.policies.serve --policy MODULE:CALLABLE [--host H] [--port P]``."""
    parser = argparse.ArgumentParser(
        prog="python -m pytest_pbs.policies.serve",
        description="Serve a local policy over openpi's websocket protocol.",
    )
    parser.add_argument("--policy", required=True, help="MODULE:CALLABLE returning the policy")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--chunk-size", type=int, default=1, help="actions per answer")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    server = OpenpiPolicyServer(
        _load_factory(args.policy),
        host=args.host,
        port=args.port,
        chunk_size=args.chunk_size,
        metadata={"served_by": "pytest-pbs", "policy": args.policy},
    )
    print(f"serving {args.policy} at {server.uri}", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
