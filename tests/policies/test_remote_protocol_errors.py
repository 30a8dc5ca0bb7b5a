"""One malformed answer is a protocol error of its own slot, naming the server; a vla-eval
episode whose connection was reopened starts again with ``episode_start``."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("msgpack")

from loopback_servers import (
    loopback_counting_model,
    loopback_openpi_server,
    loopback_vla_eval_server,
)

from pytest_pbs.policies.remote import (
    RemoteBatchError,
    RemotePolicy,
    RemotePolicyError,
    RemoteProtocolError,
)


def _observation(slot: int) -> dict[str, Any]:
    return {
        "observation.state": np.full(8, float(slot), dtype=np.float32),
        "observation.images.agentview": np.zeros((16, 16, 3), dtype=np.uint8),
        "task": "pick up the bowl",
    }


def _by_slot(bad: dict[str, Any]) -> Any:
    """Answer ``bad`` to the observation of slot 1 (state 1.0), a good chunk to the others."""

    def answer(obs: dict[str, Any]) -> dict[str, Any]:
        if float(np.asarray(obs["observation/state"])[0]) == 1.0:
            return bad
        return {"actions": np.zeros((5, 7), dtype=np.float32)}

    return answer


@pytest.mark.parametrize(
    ("bad", "field"),
    [
        ({"actions": "garbage"}, "'actions' that are not numbers"),
        ({"actions": [[1.0, "x"]]}, "'actions' that are not numbers"),
        ({"actions": np.zeros((5, 7)), "server_timing": {"infer_ms": "fast"}}, "infer_ms"),
        ({"actions": np.zeros((5, 7)), "server_timing": "soon"}, "infer_ms"),
        ({"actions": np.zeros((0, 7))}, "H x action_dim"),
        ({"no_actions": 1}, "without 'actions'"),
    ],
)
def test_a_malformed_answer_fails_its_slot_only_naming_the_server(
    bad: dict[str, Any], field: str
) -> None:
    with loopback_openpi_server(_by_slot(bad)) as server:
        client = RemotePolicy(server.uri, retries=0)
        for slot in range(3):
            client.reset_slot(slot)
        with pytest.raises(RemoteBatchError) as info:
            client.select_actions({slot: _observation(slot) for slot in range(3)})
        client.close()
    assert set(info.value.errors) == {1} and set(info.value.actions) == {0, 2}
    error = info.value.errors[1]
    assert isinstance(error, RemoteProtocolError)
    assert f"policy server at {server.uri}" in str(error) and field in str(error)


def test_a_malformed_answer_to_one_policy_is_a_protocol_error_too() -> None:
    with loopback_openpi_server(lambda obs: {"actions": "garbage"}) as server:
        client = RemotePolicy(server.uri, retries=0)
        with pytest.raises(RemoteProtocolError, match=f"policy server at {server.uri}"):
            client.select_action(_observation(0))
        client.close()


@pytest.mark.parametrize("max_batch", ["many", 2.5, 0, True])
def test_a_malformed_max_batch_is_a_protocol_error_of_every_slot(max_batch: Any) -> None:
    metadata = {"capabilities": {"batch": True, "max_batch": max_batch}}
    with loopback_openpi_server(_by_slot({}), metadata=metadata) as server:
        client = RemotePolicy(server.uri, retries=0)
        with pytest.raises(RemoteBatchError) as info:
            client.select_actions({0: _observation(0), 2: _observation(2)})
        client.close()
    assert set(info.value.errors) == {0, 2}
    for error in info.value.errors.values():
        assert isinstance(error, RemoteProtocolError)
        assert "capabilities.max_batch" in str(error) and server.uri in str(error)


def test_a_reopened_vla_eval_connection_starts_the_episode_again() -> None:
    with (
        loopback_vla_eval_server(loopback_counting_model(chunk=2), drop_after=3) as server,
        RemotePolicy(server.uri, backoff=0.01) as client,
    ):
        client.reset(seed=9)
        actions = [client.select_action(_observation(0)) for _ in range(5)]
    kinds = [kind for kind, _ in server.frames]
    assert len(actions) == 5 and client.stats.reconnects == 1
    assert kinds == (
        ["hello", "episode_start"]
        + ["observation"] * 4  # the 4th is the one the server dropped the connection on
        + ["hello", "episode_start"]
        + ["observation"] * 2
    )
    starts = [payload for kind, payload in server.frames if kind == "episode_start"]
    assert starts[0] == starts[1] == {"task": {"name": "pick up the bowl"}, "seed": 9}
    assert client.stats.episode_restarts == 1


def test_a_protocol_error_is_a_remote_policy_error() -> None:
    assert issubclass(RemoteProtocolError, RemotePolicyError)
