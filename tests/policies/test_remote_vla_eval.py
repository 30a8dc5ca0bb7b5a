"""The vla-eval client against a loopback stand-in of a vla-eval model server."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

msgpack = pytest.importorskip("msgpack")
pytest.importorskip("websockets")

from loopback_servers import (  # noqa: E402
    loopback_counting_model,
    loopback_vla_eval_server,
    read_vla_frame,
    vla_frame,
)

from pytest_pbs.policies import EpisodeOutcome, open_policy  # noqa: E402
from pytest_pbs.policies.remote import RemoteBatchError, RemotePolicy, RemotePolicyError  # noqa: E402
from pytest_pbs.policies.remote.codecs import pack_frame, unpack_frame  # noqa: E402
from pytest_pbs.policies.remote.openpi_wire import WireFormatError  # noqa: E402
from pytest_pbs.policies.remote.vla_eval import VlaEvalObservationMapping  # noqa: E402
from pytest_pbs.run.rollout import run_rollout  # noqa: E402


def observation(step: float = 0.0, task: str = "pick up the bowl") -> dict[str, Any]:
    rng = np.random.default_rng(0)
    return {
        "observation.state": np.full(8, step, dtype=np.float32),
        "observation.images.agentview": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
        "observation.images.robot0_eye_in_hand": rng.integers(0, 255, (32, 32, 3), np.uint8),
        "task": task,
    }


class _Scene:
    """Test double: a LIBERO-shaped scene without physics; succeeds after 12 steps."""

    horizon = 20

    def __init__(self, task: str) -> None:
        self.task, self.t = task, 0

    def reset(self, distractor_xy: Any, seed: int) -> dict:
        self.t = 0
        return observation(0, self.task)

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        self.t += 1
        return observation(self.t, self.task), self.t >= 12

    def success(self) -> bool:
        return self.t >= 12


# ---------------------------------------------------------------------- wire format
def test_frames_are_what_the_protocol_says() -> None:
    image = np.arange(4 * 4 * 3, dtype=np.uint8).reshape(4, 4, 3)
    state = np.array([0.5, -1.0], dtype=np.float32)
    data = pack_frame("observation", {"images": {"agentview": image}, "states": state}, seq=7)
    frame = read_vla_frame(data)  # the stand-in's own reader
    assert set(frame) == {"type", "payload", "seq", "timestamp"}
    assert frame["type"] == "observation" and frame["seq"] == 7
    np.testing.assert_array_equal(frame["payload"]["images"]["agentview"], image)  # PNG: exact
    raw = msgpack.unpackb(data, raw=False)
    assert raw["payload"]["images"]["agentview"]["__image__"] is True
    assert raw["payload"]["images"]["agentview"]["format"] == "png"
    assert raw["payload"]["images"]["agentview"]["data"][:8] == b"\x89PNG\r\n\x1a\n"
    assert raw["payload"]["states"] == {
        "__ndarray__": True,
        "data": state.tobytes(),
        "dtype": "<f4",
        "shape": [2],
    }
    kind, payload, seq = unpack_frame(vla_frame("action", {"actions": state}, 3))
    assert (kind, seq) == ("action", 3)
    np.testing.assert_array_equal(payload["actions"], state)


def test_frames_refuse_what_could_carry_code() -> None:
    forged = msgpack.packb(
        {
            "type": "action",
            "seq": 1,
            "timestamp": 0.0,
            "payload": {"actions": {"__ndarray__": True, "data": b"", "dtype": "|O", "shape": [0]}},
        },
        use_bin_type=True,
    )
    with pytest.raises(WireFormatError, match="refusing"):
        unpack_frame(forged)
    with pytest.raises(WireFormatError, match="unknown vla-eval frame type"):
        unpack_frame(msgpack.packb({"type": "x", "payload": {}, "seq": 0, "timestamp": 0}))
    with pytest.raises(WireFormatError, match="without"):
        unpack_frame(msgpack.packb({"type": "action"}))


def test_observation_mapping_names_libero_cameras_as_vla_eval_does() -> None:
    payload = VlaEvalObservationMapping()(observation(1.0))
    assert set(payload) == {"images", "task_description", "states"}
    assert set(payload["images"]) == {"agentview", "wrist"}
    upright = observation(1.0)["observation.images.agentview"]
    np.testing.assert_array_equal(payload["images"]["agentview"], upright[:, ::-1])
    assert payload["states"].dtype == np.float32 and payload["states"].shape == (8,)
    plain = VlaEvalObservationMapping(cameras={"agentview": "image"}, mirror=False, size=64)(
        observation()
    )
    assert set(plain["images"]) == {"image"} and plain["images"]["image"].shape == (64, 64, 3)


# ---------------------------------------------------------------------- protocol
def test_hello_handshake_and_server_metadata() -> None:
    with (
        loopback_vla_eval_server(loopback_counting_model()) as server,
        RemotePolicy(server.uri) as client,
    ):
        metadata = client.metadata
    assert metadata["model_server"] == "loopback_vla_eval_server"
    assert metadata["capabilities"] == {} and "observation_spec" in metadata
    kind, hello = server.frames[0]
    assert kind == "hello" and hello["protocol_version"] == 1
    assert hello["harness_version"].startswith("pytest-pbs")


def test_a_rollout_is_one_episode_with_one_observation_per_step() -> None:
    model = loopback_counting_model(chunk=8)
    with loopback_vla_eval_server(model) as server, RemotePolicy(server.uri) as client:
        client.reset()
        actions = [client.select_action(observation(step)) for step in range(10)]
        client.end_episode(EpisodeOutcome(success=True, steps=10))
        assert client.replan_steps is None  # the server chunks, one action per answer
    kinds = [k for k, _ in server.frames]
    assert kinds == ["hello", "episode_start"] + ["observation"] * 10 + ["episode_end"]
    assert server.frames[1][1] == {"task": {"name": "pick up the bowl"}}
    assert server.frames[-1][1] == {"metrics": {"success": True}, "steps": 10, "error": None}
    assert model.requests == 2  # the server's own chunk of 8, then a new one
    assert [a[1] for a in actions] == [0, 1, 2, 3, 4, 5, 6, 7, 0, 1]
    assert [a[2] for a in actions] == [0] * 8 + [8, 8]
    assert all(a.shape == (7,) for a in actions)


def test_the_rollout_seed_goes_out_with_episode_start() -> None:
    with (
        loopback_vla_eval_server(loopback_counting_model()) as server,
        RemotePolicy(server.uri) as client,
    ):
        client.reset(seed=42)
        client.select_action(observation())
        client.reset_slot(3, seed=7)
        client.select_actions({3: observation(task="other")})
    starts = [p for k, p in server.frames if k == "episode_start"]
    assert starts == [
        {"task": {"name": "pick up the bowl"}, "seed": 42},
        {"task": {"name": "other"}, "seed": 7},
    ]


def test_an_error_frame_is_an_error_outcome_and_the_connection_stays() -> None:
    with (
        loopback_vla_eval_server(loopback_counting_model()) as server,
        RemotePolicy(server.uri) as client,
    ):
        bad = run_rollout(_Scene("explode"), client, (0.0, 0.0), seed=1)  # type: ignore[arg-type]
        good = run_rollout(_Scene("fine"), client, (0.0, 0.0), seed=1)  # type: ignore[arg-type]
    assert bad.error is not None and "synthetic model failure" in bad.error
    assert "observation_failed" in bad.error and not bad.failed
    assert good.error is None and good.success and good.steps == 12
    assert server.connections == 1


def test_another_protocol_version_is_refused() -> None:
    with loopback_vla_eval_server(loopback_counting_model(), protocol_version=2) as server:
        client = RemotePolicy(server.uri)
        with pytest.raises(RemotePolicyError, match="speaks protocol version 2"):
            client.select_action(observation())


def test_a_dropped_connection_is_reopened_with_a_new_hello() -> None:
    with (
        loopback_vla_eval_server(loopback_counting_model(chunk=2), drop_after=3) as server,
        RemotePolicy(server.uri, backoff=0.01) as client,
    ):
        client.reset()
        actions = [client.select_action(observation(step)) for step in range(5)]
    assert len(actions) == 5 and client.stats.reconnects == 1
    assert [k for k, _ in server.frames].count("hello") == 2


def test_no_server_is_a_clear_error() -> None:
    with loopback_vla_eval_server(loopback_counting_model()) as server:
        uri = server.uri
    with pytest.raises(RemotePolicyError, match=r"no policy server at ws://127\.0\.0\.1"):
        RemotePolicy(uri, connect_timeout=0.3).select_action(observation())


def test_lockstep_slots_keep_their_own_episodes_and_connections() -> None:
    model = loopback_counting_model(chunk=3)
    with loopback_vla_eval_server(model) as server:
        client = open_policy(server.uri)
        for slot in range(3):
            client.reset_slot(slot)
        firsts = client.select_actions({s: observation(10 * s, task=f"task {s}") for s in range(3)})
        for _ in range(3):
            client.select_actions({s: observation(10 * s, task=f"task {s}") for s in range(3)})
        client.reset_slot(1)  # a new episode in slot 1: the server drops its chunk
        with pytest.raises(RemoteBatchError) as info:
            client.select_actions({0: observation(task="task 0"), 1: observation(task="explode")})
        for slot in range(3):
            client.end_slot(slot, EpisodeOutcome(success=False, steps=4))
        client.close()
    assert server.connections == 3
    assert {tuple(a[2:3]) for a in firsts.values()} == {(0.0,), (10.0,), (20.0,)}
    starts = sorted(p["task"]["name"] for k, p in server.frames if k == "episode_start")
    assert starts == ["explode", "task 0", "task 1", "task 2"]
    assert set(info.value.errors) == {1} and set(info.value.actions) == {0}
    assert [k for k, _ in server.frames].count("episode_end") == 3
