"""The client every protocol shares: :class:`RemotePolicy`, one episode stream per slot.

:class:`RemotePolicy` is a plain and a *batched* policy: ``reset_slot`` / ``select_actions``
keep one episode per slot, each with its own connection and action queue; requests of several
slots are in flight at once (one batched request where the server is ``pytest-pbs serve``,
which says so in its metadata). Connections that break are reopened with backoff (``retries``
times, then a :class:`RemotePolicyError` naming the address); each request has ``timeout``
seconds in total (:mod:`.receive`). One slot's failure, a malformed answer included, is that
slot's error (:class:`RemoteBatchError`), never the batch's.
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
from typing import Literal, TypeVar

import numpy as np

from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import EpisodeOutcome, Observation, SlotErrors
from pytest_pbs.policies.remote import oft, vla_eval
from pytest_pbs.policies.remote.address import parse_policy_address, query_option
from pytest_pbs.policies.remote.answers import action_chunk, server_seconds
from pytest_pbs.policies.remote.openpi import (
    SEED_KEY,
    LiberoObservationMapping,
    OpenpiTransport,
)
from pytest_pbs.policies.remote.receive import DEFAULT_MAX_FRAME_BYTES, Deadline
from pytest_pbs.policies.remote.transport import (
    ConnectionLost,
    RemotePolicyError,
    RemoteProtocolError,
    Transport,
)

__all__ = ["RemoteBatchError", "RemoteChunkWarning", "RemotePolicy", "RemoteStats"]

_T = TypeVar("_T")
_TASK = "task"

ObservationMapping = Callable[[Observation], dict[str, object]]
ActionTransform = Callable[[np.ndarray], np.ndarray]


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
    episode_restarts : int
        Episodes started again on a reopened connection (vla-eval's ``episode_start``).
    per_call : list of float
        Wall time of each round trip.
    """

    inferences: int = 0
    round_trip: float = 0.0
    server: float = 0.0
    actions: int = 0
    reconnects: int = 0
    episode_restarts: int = 0
    per_call: list[float] = field(default_factory=list)


@dataclass
class _Slot:
    """One episode stream: its connection, its action queue, its episode state."""

    transport: Transport
    queue: deque[np.ndarray] = field(default_factory=deque)
    episode_started: bool = False
    task: str = ""
    seed: int | None = None
    chunks: int = 0


def _replan(replan_steps: int | Literal["chunk"] | None, protocol: str) -> int | None:
    if replan_steps is None:
        replan_steps = 5 if protocol == "openpi" else "chunk"
    if replan_steps != "chunk" and (
        isinstance(replan_steps, bool) or not isinstance(replan_steps, int) or replan_steps < 1
    ):
        raise PbsInputError(
            f"replan_steps must be an integer >= 1 or 'chunk', got {replan_steps!r}"
        )
    return None if replan_steps == "chunk" else int(replan_steps)


class RemotePolicy:
    """A :class:`~pytest_pbs.policies.base.Policy` (and batched policy) asking a server.

    Parameters
    ----------
    uri
        ``ws://host:port`` (openpi), ``vla-eval://host:port`` or ``http://host:port/act``
        (OpenVLA-OFT); see :func:`~.address.parse_policy_address`.
    mapping
        Scene observation -> server observation; default per protocol
        (:class:`~.openpi.LiberoObservationMapping`, :class:`~.vla_eval.VlaEvalObservationMapping`,
        :class:`~.oft.OftObservationMapping` for the deployment).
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
        Seconds for the handshake, and for each request in total (sending, reading the
        answer however it is spread, reconnecting).
    api_key
        openpi only: sent as ``Authorization: Api-Key <key>``.
    retries, backoff
        After a broken connection: reopen up to ``retries`` times, waiting ``backoff``,
        ``2 * backoff``, ... seconds, before a :class:`RemotePolicyError` naming the address.
    action_transform
        Applied to each chunk after the checks; default per protocol (OFT's LIBERO deployment:
        its gripper mapping, :func:`~.oft.oft_libero_gripper`; its ALOHA one: none).
    oft_deployment
        OpenVLA-OFT only: ``"libero"`` or ``"aloha"`` (:data:`~.oft.DEPLOYMENTS`); default the
        address's ``?deployment=``, else ``"libero"``.
    max_frame_bytes
        The largest frame or HTTP answer read from the server.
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
        oft_deployment: str | None = None,
        max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES,
    ) -> None:
        self.protocol, self.address = parse_policy_address(uri)
        self.uri = uri
        #: replan_steps left to its default: the server's advertised horizon may set it
        self._replan_from_server = replan_steps is None
        self.replan_steps = _replan(replan_steps, self.protocol)
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise PbsInputError(f"retries must be an integer >= 0, got {retries!r}")
        self.action_dim = action_dim
        self.connect_timeout = float(connect_timeout)
        self.timeout = float(timeout)
        self.api_key = api_key
        self.retries = retries
        self.backoff = float(backoff)
        self.max_frame_bytes = int(max_frame_bytes)
        self.deployment: oft.OftDeployment | None = None
        if self.protocol == "oft":
            self.deployment = oft.deployment(oft_deployment or query_option(uri, "deployment"))
            if action_transform is None and self.deployment.map_gripper:
                action_transform = oft.oft_libero_gripper
        self.mapping: ObservationMapping = mapping or self._default_mapping()
        self.action_transform = action_transform
        self.stats = RemoteStats()
        self._stats_lock = threading.Lock()
        self._slots: dict[int, _Slot] = {}
        self._batch_transport: OpenpiTransport | None = None
        self._metadata: dict[str, object] | None = None
        self._max_batch = 1
        self._sends_seed = False
        self._pool: ThreadPoolExecutor | None = None
        self._warned_short = False

    def _default_mapping(self) -> ObservationMapping:
        if self.protocol == "openpi":
            return LiberoObservationMapping()
        if self.protocol == "vla-eval":
            return vla_eval.VlaEvalObservationMapping()
        assert self.deployment is not None
        return oft.OftObservationMapping(deployment=self.deployment.name)

    def _make_transport(self) -> Transport:
        if self.protocol == "openpi":
            return OpenpiTransport(self.address, self.api_key, self.max_frame_bytes)
        if self.protocol == "vla-eval":
            return vla_eval.VlaEvalTransport(self.address, self.max_frame_bytes)
        return oft.OftTransport(self.address, self.max_frame_bytes)

    @property
    def server(self) -> str:
        """How messages name the server."""
        kind = {"openpi": "policy server", "vla-eval": "vla-eval server"}
        return f"{kind.get(self.protocol, 'OpenVLA-OFT server')} at {self.address}"

    @property
    def path(self) -> str:
        """The server address (what a report names as the policy)."""
        return self.uri

    def __repr__(self) -> str:
        return f"RemotePolicy({self.protocol} at {self.address!r})"

    # ------------------------------------------------------------------ connections
    def _slot(self, slot: int) -> _Slot:
        if slot not in self._slots:
            self._slots[slot] = _Slot(self._make_transport())
        return self._slots[slot]

    def _open(self, transport: Transport, deadline: Deadline | None = None) -> None:
        """Open ``transport``, retrying for ``connect_timeout`` while nothing listens (within
        ``deadline`` where a request is waiting)."""
        give_up = time.monotonic() + self.connect_timeout
        wait = self.backoff
        while True:
            try:
                metadata = transport.open(deadline or Deadline(self.timeout, self.server))
            except ConnectionLost as exc:
                if time.monotonic() >= give_up:
                    raise RemotePolicyError(
                        f"no policy server at {self.address} after "
                        f"{self.connect_timeout:g} s: {exc}"
                    ) from exc
                pause = min(wait, max(0.0, give_up - time.monotonic()) + 0.01)
                if deadline is not None:
                    pause = min(pause, deadline.left("connection"))
                time.sleep(pause)
                wait = min(wait * 2, 2.0)
                continue
            if self._metadata is None:
                self._adopt(metadata)
            return

    def _adopt(self, metadata: Mapping[str, object]) -> None:
        """Take the server's capabilities and horizon (checked) from its first metadata."""
        caps = metadata.get("capabilities", {})
        if not isinstance(caps, Mapping):
            raise RemoteProtocolError(
                f"{self.server}: metadata 'capabilities' is a {type(caps).__name__}, not a map"
            )
        max_batch = caps.get("max_batch", 1) if caps.get("batch") else 1
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise RemoteProtocolError(
                f"{self.server}: metadata capabilities.max_batch is {max_batch!r}, not an "
                "integer >= 1"
            )
        self._max_batch = max_batch if self.protocol == "openpi" else 1
        self._sends_seed = self.protocol == "openpi" and caps.get("seed") is True
        self._adopt_advertised_horizon(metadata)
        self._metadata = dict(metadata)

    def _adopt_advertised_horizon(self, metadata: Mapping[str, object]) -> None:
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

    def _ensure_open(self, state: _Slot, deadline: Deadline | None = None) -> None:
        """Open ``state``'s connection if it is closed; on a reopened connection the running
        episode starts again (the server's episode state went with the old connection)."""
        if state.transport.connected:
            return
        self._open(state.transport, deadline)
        if state.episode_started and self.protocol == "vla-eval":
            state.transport.start_episode(state.task, state.seed)
            self.stats.episode_restarts += 1

    def _with_retries(self, state: _Slot, call: Callable[[], _T], deadline: Deadline) -> _T:
        """``call()`` on an open connection; reopen and repeat after a broken one."""
        attempt = 0
        while True:
            try:
                self._ensure_open(state, deadline)
                return call()
            except ConnectionLost as exc:
                state.transport.close()
                if attempt >= self.retries:
                    raise RemotePolicyError(
                        f"{self.server}: connection lost {attempt + 1} times in a row, last: {exc}"
                    ) from exc
                time.sleep(min(self.backoff * 2**attempt, deadline.left("reconnect")))
                attempt += 1
                self.stats.reconnects += 1

    @property
    def metadata(self) -> dict[str, object]:
        """The server's metadata (openpi's first frame, vla-eval's ``hello``); connects."""
        if self._metadata is None:
            self._ensure_open(self._slot(0))
        assert self._metadata is not None  # set by _open
        return self._metadata

    def close(self) -> None:
        """Close every connection (a later call reconnects)."""
        for state in self._slots.values():
            state.transport.close()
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
    def infer(self, request: Mapping[str, object], slot: int = 0) -> dict[str, object]:
        """One round trip on ``slot``'s connection: an observation in the server's format in,
        its answer out, within ``timeout`` seconds in total.

        Raises
        ------
        RemotePolicyError
            If the server answers with an error, out of protocol, not within ``timeout``, or
            stays unreachable after ``retries`` reconnects.
        """
        state = self._slot(slot)
        deadline = Deadline(self.timeout, self.server)
        start = time.perf_counter()
        response = self._with_retries(
            state, lambda: state.transport.request(self._seeded(state, request), deadline), deadline
        )
        self._count(response, time.perf_counter() - start)
        return response

    def _count(self, response: Mapping[str, object], elapsed: float) -> None:
        server = server_seconds(response, self.server)
        with self._stats_lock:  # slots answer from several threads
            self.stats.inferences += 1
            self.stats.round_trip += elapsed
            self.stats.per_call.append(elapsed)
            self.stats.server += server

    def _chunk(self, response: Mapping[str, object]) -> np.ndarray:
        hint = ""
        if self.deployment is not None:
            hint = f" (OpenVLA-OFT's {self.deployment.name} deployment answers "
            hint += f"{self.deployment.action_dim}-d actions: check oft_deployment=)"
        chunk = action_chunk(response, self.server, self.action_dim, hint)
        self._warn_if_short(chunk)
        if self.action_transform is not None:
            chunk = np.asarray(self.action_transform(chunk), dtype=np.float64)
        return chunk

    def _warn_if_short(self, chunk: np.ndarray) -> None:
        short = self.replan_steps is not None and chunk.shape[0] < self.replan_steps
        if short and not self._warned_short:
            warnings.warn(
                f"{self.server} answered a chunk of {chunk.shape[0]} actions, shorter than "
                f"replan_steps={self.replan_steps}: all of it is executed and the next step "
                "asks again",
                RemoteChunkWarning,
                stacklevel=4,
            )
            self._warned_short = True

    def _seeded(self, state: _Slot, request: Mapping[str, object]) -> Mapping[str, object]:
        """``request`` with the slot's ``[seed, chunk index]`` where the server takes one
        (``pytest-pbs serve``'s ``capabilities.seed``)."""
        if not self._sends_seed or state.seed is None:
            return request
        return {**request, SEED_KEY: [state.seed, state.chunks]}

    def _queue(self, state: _Slot, chunk: np.ndarray) -> None:
        state.queue.extend(chunk if self.replan_steps is None else chunk[: self.replan_steps])
        state.chunks += 1

    def _start_episode(self, state: _Slot, observation: Observation) -> None:
        if not state.episode_started:
            state.task = str(observation.get(_TASK, ""))
            deadline = Deadline(self.timeout, self.server)
            self._with_retries(
                state, lambda: state.transport.start_episode(state.task, state.seed), deadline
            )
            state.episode_started = True

    # ------------------------------------------------------------------ Policy
    def reset(self, seed: int | None = None) -> None:
        """A new episode: drop the rest of the last chunk (vla-eval: a new ``episode_start``,
        carrying ``seed``)."""
        self.reset_slot(0, seed)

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

    def reset_slot(self, slot: int, seed: int | None = None) -> None:
        """A new episode starts in ``slot`` (its own connection and action queue); ``seed``
        goes to the server where its protocol carries one (vla-eval's ``episode_start``)."""
        state = self._slot(slot)
        state.queue.clear()
        state.episode_started = False
        state.seed = None if seed is None else int(seed)
        state.chunks = 0

    def end_slot(self, slot: int, outcome: EpisodeOutcome) -> None:
        """The episode in ``slot`` ended with ``outcome``."""
        state = self._slots.get(slot)
        if state is None or not state.episode_started:
            return
        state.episode_started = False
        if state.transport.connected:
            try:
                state.transport.end_episode(outcome)
            except ConnectionLost:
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
        requests: dict[int, dict[str, object]] = {}
        for s in need:
            try:
                requests[s] = self.mapping(observations[s])
            except Exception as exc:
                errors[s] = exc
        for s, outcome in self._infer_many(requests, observations).items():
            try:
                if isinstance(outcome, BaseException):
                    raise outcome
                self._queue(self._slots[s], self._chunk(outcome))
            except Exception as exc:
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
        self, requests: dict[int, dict[str, object]], observations: Mapping[int, Observation]
    ) -> dict[int, dict[str, object] | Exception]:
        if not requests:
            return {}
        try:
            batch = self._batch_size()
        except Exception as exc:
            return dict.fromkeys(requests, exc)
        if batch > 1 and len(requests) > 1:
            return self._infer_batched(requests, batch)
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=32, thread_name_prefix="pbs-remote")

        def one(s: int) -> dict[str, object] | Exception:
            try:
                self._start_episode(self._slot(s), observations[s])
                return self.infer(requests[s], slot=s)
            except Exception as exc:  # this slot's failure, whatever it is
                return exc

        futures = {s: self._pool.submit(one, s) for s in requests}
        return {s: f.result() for s, f in futures.items()}

    def _batch_size(self) -> int:
        if self.protocol != "openpi":
            return 1
        _ = self.metadata  # connects, adopts the capabilities
        return self._max_batch

    def _infer_batched(
        self, requests: dict[int, dict[str, object]], batch: int
    ) -> dict[int, dict[str, object] | Exception]:
        if self._batch_transport is None:
            self._batch_transport = OpenpiTransport(
                self.address, self.api_key, self.max_frame_bytes
            )
        state = _Slot(self._batch_transport)
        slots = sorted(requests)
        out: dict[int, dict[str, object] | Exception] = {}
        for i in range(0, len(slots), batch):
            part = slots[i : i + batch]
            seeded = {s: dict(self._seeded(self._slots[s], requests[s])) for s in part}
            out.update(self._one_batch(state, seeded))
        return out

    def _one_batch(
        self, state: _Slot, requests: dict[int, dict[str, object]]
    ) -> dict[int, dict[str, object] | Exception]:
        assert self._batch_transport is not None
        deadline = Deadline(self.timeout, self.server)
        start = time.perf_counter()
        call = functools.partial(
            self._batch_transport.request_batch, list(requests.values()), deadline
        )
        try:
            answers = self._with_retries(state, call, deadline)
        except RemotePolicyError as exc:
            return dict.fromkeys(requests, exc)
        elapsed = time.perf_counter() - start
        out: dict[int, dict[str, object] | Exception] = {}
        for s, answer in zip(requests, answers, strict=True):
            if not isinstance(answer, dict):
                out[s] = RemotePolicyError(answer)
                continue
            try:
                self._count(answer, elapsed / len(requests))
                out[s] = answer
            except RemotePolicyError as exc:
                out[s] = exc
        return out
