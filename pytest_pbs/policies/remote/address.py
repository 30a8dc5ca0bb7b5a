"""Policy-server addresses: which protocol an address names, and where to connect.

``ws://`` / ``wss://`` -> openpi; ``vla-eval://H:P`` -> vla-eval at ``ws://H:P``;
``http(s)://H:P[/act]`` -> OpenVLA-OFT at ``http(s)://H:P/act``. An OpenVLA-OFT address may
name its deployment, ``http://H:P/act?deployment=aloha`` (the server cannot be asked; see
:mod:`.oft`).
"""

from __future__ import annotations

from typing import Literal
from urllib.parse import parse_qs, urlsplit

from pytest_pbs.errors import PbsInputError

__all__ = ["Protocol", "parse_policy_address", "parse_ws_uri", "query_option"]

Protocol = Literal["openpi", "vla-eval", "oft"]

_FORMS = (
    "ws://HOST:PORT (openpi), vla-eval://HOST:PORT (vla-eval), http://HOST:PORT/act (OpenVLA-OFT)"
)
_SCHEMES = ("ws", "wss", "vla-eval", "http", "https")


def _port(uri: str) -> int | None:
    try:
        return urlsplit(uri).port
    except ValueError:
        return None


def parse_policy_address(uri: str) -> tuple[Protocol, str]:
    """The protocol of a policy-server address, and the address to connect to.

    ``ws://`` / ``wss://`` -> openpi (unchanged); ``vla-eval://H:P`` -> vla-eval at
    ``ws://H:P``; ``http(s)://H:P[/act]`` -> OpenVLA-OFT at ``http(s)://H:P/act`` (a query such
    as ``?deployment=aloha`` is an option of this client, not sent: :func:`query_option`).

    Raises
    ------
    PbsInputError
        If ``uri`` is none of these or has no host or port.
    """
    parts = urlsplit(uri)
    port = _port(uri)
    if not parts.hostname or port is None or parts.scheme not in _SCHEMES:
        raise PbsInputError(
            f"policy address {uri!r} is not a policy-server address: expected {_FORMS}"
        )
    host = parts.hostname
    netloc = f"{host}:{port}" if ":" not in host else f"[{host}]:{port}"
    if parts.scheme in ("ws", "wss"):
        return "openpi", uri
    if parts.scheme == "vla-eval":
        return "vla-eval", f"ws://{netloc}{parts.path}"
    path = parts.path if parts.path not in ("", "/") else "/act"
    return "oft", f"{parts.scheme}://{netloc}{path}"


def query_option(uri: str, name: str) -> str | None:
    """The value of ``?name=value`` in ``uri``, or None.

    Raises
    ------
    PbsInputError
        If the option is given more than once.
    """
    values = parse_qs(urlsplit(uri).query).get(name, [])
    if len(values) > 1:
        raise PbsInputError(f"policy address {uri!r} gives {name}= {len(values)} times")
    return values[0] if values else None


def parse_ws_uri(uri: str) -> str:
    """Validate a ``ws://host:port[/path]`` address (``wss://`` too) and return it.

    Raises
    ------
    PbsInputError
        If ``uri`` is not a websocket address with a host and a port.
    """
    parts = urlsplit(uri)
    if parts.scheme not in ("ws", "wss") or not parts.hostname or _port(uri) is None:
        raise PbsInputError(
            f"policy address {uri!r} is not a websocket address: expected ws://HOST:PORT "
            "(e.g. ws://gpu-box:8000 for an openpi server)"
        )
    return uri
