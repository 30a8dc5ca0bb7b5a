"""A policy behind a server: openpi (pi0, pi0.5), vla-eval, or OpenVLA-OFT's HTTP server.

``--pbs-policy`` in the examples (through :func:`pytest_pbs.policies.open_policy`) takes

- ``ws://HOST:PORT`` (or ``wss://``): **openpi**'s websocket protocol (:mod:`.openpi`);
  ``pytest-pbs serve`` speaks it too, and batches;
- ``vla-eval://HOST:PORT``: the **vla-eval** harness's websocket protocol (:mod:`.vla_eval`):
  ``hello`` handshake, ``episode_start`` / ``observation`` -> ``action`` / ``episode_end``;
  the server chunks, so one observation gets one action;
- ``http://HOST:PORT/act``: **OpenVLA-OFT**'s deployment server (:mod:`.oft`): ``POST /act``
  with json-numpy arrays, a whole chunk back, all of it executed before the next request;
  ``?deployment=aloha`` for its ALOHA deployment.

The rooms of this package: :mod:`.address` (which protocol an address names),
:mod:`.client` (:class:`RemotePolicy`, what every protocol shares: slots, chunks, retries),
one module per transport (:mod:`.openpi`, :mod:`.vla_eval`, :mod:`.oft`), :mod:`.receive`
(the one receive-with-deadline they all use), :mod:`.transport` (the transport interface and
errors) and the wire codecs (:mod:`.openpi_wire`, :mod:`.codecs`).

Where a rollout's seed goes: vla-eval's ``episode_start`` carries it; openpi's and OpenVLA-OFT's
messages have no place for one (their servers sample from their own generators).
"""

from __future__ import annotations

from pytest_pbs.policies.remote.address import parse_policy_address, parse_ws_uri
from pytest_pbs.policies.remote.client import (
    RemoteBatchError,
    RemoteChunkWarning,
    RemotePolicy,
    RemoteStats,
)
from pytest_pbs.policies.remote.openpi import (
    BATCH_KEY,
    LiberoObservationMapping,
    OpenpiTransport,
    to_openpi_observation,
)
from pytest_pbs.policies.remote.transport import (
    RemotePolicyError,
    RemoteProtocolError,
    RemoteTimeout,
    resize_with_pad,
)

__all__ = [
    "BATCH_KEY",
    "LiberoObservationMapping",
    "OpenpiTransport",
    "RemoteBatchError",
    "RemoteChunkWarning",
    "RemotePolicy",
    "RemotePolicyError",
    "RemoteProtocolError",
    "RemoteStats",
    "RemoteTimeout",
    "parse_policy_address",
    "parse_ws_uri",
    "resize_with_pad",
    "to_openpi_observation",
]
