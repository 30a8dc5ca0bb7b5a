"""A remote request's deadline is its whole time, not one read's: a server that trickles its
answer a byte at a time, or floods frames answering something else, runs out of time.

Each request runs in a thread the test waits on for a bounded time, so the test fails (rather
than hangs) where the deadline is per read."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("msgpack")
pytest.importorskip("json_numpy")

from loopback_servers import (
    loopback_counting_model,
    loopback_trickling_oft_server,
    loopback_vla_eval_server,
)

from pytest_pbs.policies.remote import RemotePolicy, RemotePolicyError


def _observation() -> dict[str, Any]:
    return {
        "observation.state": np.zeros(8, dtype=np.float32),
        "observation.images.agentview": np.zeros((32, 32, 3), dtype=np.uint8),
        "task": "pick up the bowl",
    }


def _within(seconds: float, call: Any) -> tuple[BaseException | None, float]:
    """``call()`` in a thread: what it raised and how long it took (fails the test if it has
    not returned after ``seconds``)."""
    outcome: list[BaseException | None] = []
    start = time.monotonic()

    def run() -> None:
        try:
            call()
            outcome.append(None)
        except BaseException as exc:
            outcome.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"the request was still waiting after {seconds:g} s"
    return outcome[0], time.monotonic() - start


@pytest.mark.slow
def test_an_oft_server_trickling_its_answer_runs_out_of_the_deadline() -> None:
    with loopback_trickling_oft_server(every=0.5) as server:
        client = RemotePolicy(server.uri, timeout=2.0, retries=0, connect_timeout=2.0)
        error, took = _within(20.0, lambda: client.select_action(_observation()))
        client.close()
        sent = server.bytes_sent
    assert isinstance(error, RemotePolicyError)
    assert f"OpenVLA-OFT server at {server.uri}" in str(error)
    assert "gave no answer within 2 s" in str(error) and "whole request" in str(error)
    assert 2 <= sent <= 12  # it was sending all along: each read was answered within 0.5 s
    assert took < 20.0


@pytest.mark.slow
def test_a_vla_eval_server_flooding_stale_actions_runs_out_of_the_deadline() -> None:
    model = loopback_counting_model()
    with loopback_vla_eval_server(model, stale_every=0.05) as server:
        client = RemotePolicy(server.uri, timeout=1.5, retries=0)
        client.reset()
        error, took = _within(20.0, lambda: client.select_action(_observation()))
        client.close()
        stale = server.stale_sent
    assert isinstance(error, RemotePolicyError)
    assert f"vla-eval server at ws://127.0.0.1:{server.port}" in str(error)
    assert "gave no action within 1.5 s" in str(error)
    assert stale >= 5  # a stale frame every 50 ms restarted nothing
    assert took < 20.0
