"""The one receive-with-deadline every transport uses, and the websocket pieces two share.

A request to a policy server has one :class:`Deadline`: ``timeout`` seconds for the whole of it
(sending, every frame or byte read back, any frame skipped on the way, a reconnect), never
``timeout`` per read. A server that trickles one byte every half second, or floods frames that
answer something else, runs the request out of time instead of holding it for ever.

:func:`receive` reads until an answer is accepted, each read given what is left of the
deadline; an HTTP transport gives the deadline to every socket read (:class:`DeadlineReader`),
a websocket transport to every ``recv`` (:func:`websocket_frame`).
"""

from __future__ import annotations

import io
import socket
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, TypeVar

from pytest_pbs.errors import PbsMissingExtraError
from pytest_pbs.policies.remote.transport import ConnectionLost, RemotePolicyError, RemoteTimeout

if TYPE_CHECKING:  # pragma: no cover
    from _typeshed import WriteableBuffer
    from websockets.sync.client import ClientConnection

__all__ = [
    "DEFAULT_MAX_FRAME_BYTES",
    "Deadline",
    "DeadlineReader",
    "receive",
    "websocket_connect",
    "websocket_frame",
]

_T = TypeVar("_T")
_R = TypeVar("_R")

#: The largest frame or HTTP body a client reads from a policy server (an action chunk and its
#: metadata take kilobytes; a larger answer is refused rather than held in memory).
DEFAULT_MAX_FRAME_BYTES = 16 * 2**20


class Deadline:
    """The time left to one request, counted from its creation.

    Parameters
    ----------
    seconds
        The whole request's budget.
    server
        How messages name the server (``"policy server at ws://..."``).
    """

    def __init__(self, seconds: float, server: str) -> None:
        self.seconds = float(seconds)
        self.server = server
        self._end = time.monotonic() + self.seconds

    def left(self, what: str) -> float:
        """Seconds left (> 0) for ``what``.

        Raises
        ------
        RemoteTimeout
            If none are left.
        """
        remaining = self._end - time.monotonic()
        if remaining <= 0:
            raise self.expired(what)
        return remaining

    def expired(self, what: str) -> RemoteTimeout:
        """The error of a request that ran out of time waiting for ``what``."""
        return RemoteTimeout(
            f"{self.server} gave no {what} within {self.seconds:g} s (the deadline of the whole "
            "request, however the server spreads its bytes or frames)"
        )


def receive(
    read: Callable[[Deadline], _T],
    deadline: Deadline,
    what: str,
    accept: Callable[[_T], _R | None],
) -> _R:
    """Read until ``accept`` takes an item, within ``deadline`` in total.

    Parameters
    ----------
    read
        Reads one item (a frame, a whole HTTP answer), passing the deadline to every blocking
        call it makes; raises ``TimeoutError`` when a call runs out of it.
    deadline
        The request's deadline.
    what
        What is awaited, for the timeout message.
    accept
        The answer for an item, or None to skip it and read on (a late answer to an earlier
        request). It may raise :class:`RemotePolicyError` for an item out of protocol.

    Raises
    ------
    RemoteTimeout
        If the deadline passes first.
    """
    while True:
        try:
            item = read(deadline)
        except TimeoutError:
            raise deadline.expired(what) from None
        answer = accept(item)
        if answer is not None:
            return answer
        deadline.left(what)


class DeadlineReader(io.RawIOBase):
    """A socket's receiving side whose every read gets what is left of a deadline.

    ``http.client`` reads a response through ``sock.makefile("rb")``; given this reader's
    buffered form instead, a response trickled byte by byte still ends at the deadline.
    Reads past ``limit`` bytes fail (a body larger than any answer).
    """

    def __init__(self, sock: socket.socket, deadline: Deadline, what: str, limit: int) -> None:
        super().__init__()
        self._sock = sock
        self._deadline = deadline
        self._what = what
        self._left = int(limit)

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: WriteableBuffer) -> int:
        if self._left <= 0:
            raise RemotePolicyError(
                f"{self._deadline.server} sent more than the answer limit; refusing to read on"
            )
        self._sock.settimeout(self._deadline.left(self._what))
        view = memoryview(buffer)[: self._left]
        count = self._sock.recv_into(view)
        self._left -= count
        return count


def websocket_connect(
    address: str,
    deadline: Deadline,
    max_size: int | None,
    headers: Mapping[str, str] | None = None,
) -> ClientConnection:
    """An open websocket to ``address`` (a sync ``websockets`` client connection).

    Raises
    ------
    ConnectionLost
        If nothing listens there (refused, unreachable, the opening timed out).
    RemotePolicyError
        If the server refused the handshake.
    PbsMissingExtraError
        Without ``websockets`` (extra ``remote``).
    """
    try:
        from websockets.exceptions import InvalidHandshake, InvalidURI
        from websockets.sync.client import connect
    except ModuleNotFoundError as exc:
        raise PbsMissingExtraError("websockets", extra="remote") from exc
    try:
        return connect(
            address,
            compression=None,
            max_size=max_size,
            additional_headers=dict(headers) if headers else None,
            open_timeout=deadline.left("websocket handshake"),
            ping_interval=None,
        ).__enter__()  # websockets >= 17 wants the context manager; closed by the caller
    except (InvalidHandshake, InvalidURI) as exc:
        raise RemotePolicyError(
            f"{deadline.server} refused the websocket handshake: {exc}"
        ) from exc
    except OSError as exc:  # refused, unreachable, open timeout
        raise ConnectionLost(str(exc) or type(exc).__name__) from exc


def websocket_frame(conn: ClientConnection | None, deadline: Deadline, what: str) -> bytes | str:
    """One frame from ``conn``, waiting at most what is left of ``deadline``.

    Raises
    ------
    ConnectionLost
        If the connection closed or broke (the caller may reconnect).
    RemotePolicyError
        If the frame is larger than the connection's ``max_size``.
    TimeoutError
        If the deadline passed (:func:`receive` turns it into :class:`RemoteTimeout`).
    """
    from websockets.exceptions import ConnectionClosed, PayloadTooBig

    if conn is None:
        raise ConnectionLost("not connected")
    try:
        frame: bytes | str = conn.recv(timeout=deadline.left(what))
    except TimeoutError:
        raise
    except PayloadTooBig as exc:
        raise RemotePolicyError(f"{deadline.server} sent an oversized frame: {exc}") from exc
    except ConnectionClosed as exc:
        if isinstance(exc.__cause__, PayloadTooBig):
            raise RemotePolicyError(
                f"{deadline.server} sent an oversized frame: {exc.__cause__}"
            ) from exc
        closed = exc.rcvd
        if closed is not None and closed.code == 1009:  # "message too big": not worth a retry
            raise RemotePolicyError(
                f"{deadline.server} refused the request as too large (websocket close 1009: "
                f"{closed.reason or 'message too big'}); a pytest-pbs server takes larger "
                "frames with --max-frame-mb"
            ) from exc
        raise ConnectionLost(f"connection closed: {exc}") from exc
    except OSError as exc:
        raise ConnectionLost(f"connection broke: {exc}") from exc
    return frame
