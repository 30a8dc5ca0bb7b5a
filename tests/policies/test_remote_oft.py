"""The OpenVLA-OFT client against a loopback stand-in of its ``/act`` server."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

json_numpy = pytest.importorskip("json_numpy")

from loopback_servers import loopback_counting_model, loopback_oft_server  # noqa: E402

from pytest_pbs.policies import EpisodeOutcome, open_policy  # noqa: E402
from pytest_pbs.policies.remote import RemotePolicy, RemotePolicyError  # noqa: E402
from pytest_pbs.policies.remote.codecs import json_dumps, json_loads  # noqa: E402
from pytest_pbs.policies.remote.oft import OftObservationMapping, oft_libero_gripper  # noqa: E402
from pytest_pbs.policies.remote.openpi_wire import WireFormatError  # noqa: E402
from pytest_pbs.run.rollout import run_rollout  # noqa: E402


def observation(step: float = 0.0, task: str = "put the bowl on the plate") -> dict[str, Any]:
    rng = np.random.default_rng(0)
    return {
        "observation.state": np.full(8, step, dtype=np.float32),
        "observation.images.agentview": rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
        "observation.images.robot0_eye_in_hand": rng.integers(0, 255, (128, 128, 3), np.uint8),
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


def _libero_process_action(action: np.ndarray) -> np.ndarray:
    """OpenVLA-OFT's LIBERO ``process_action`` as its evaluation script writes it, one step at
    a time: normalise the gripper [0, 1] -> [-1, 1], binarise by sign, then invert."""
    action = np.array(action, dtype=np.float64)
    action[..., -1] = 2 * (action[..., -1] - 0.0) / (1.0 - 0.0) - 1
    action[..., -1] = np.sign(action[..., -1])
    action[..., -1] = action[..., -1] * -1.0
    return action


def test_gripper_mapping_is_oft_libero_process_action() -> None:
    rng = np.random.default_rng(3)
    chunk = rng.random((8, 7))
    chunk[:2, -1] = [0.0, 1.0]
    np.testing.assert_array_equal(oft_libero_gripper(chunk), _libero_process_action(chunk))
    assert oft_libero_gripper(chunk)[:2, -1].tolist() == [1.0, -1.0]  # 0 -> close, 1 -> open


def test_json_numpy_codec() -> None:
    text = json_dumps({"state": np.arange(3, dtype=np.float64), "instruction": "x"})
    assert '"__numpy__"' in text
    back = json_loads(text)
    np.testing.assert_array_equal(back["state"], [0.0, 1.0, 2.0])
    assert json_numpy.loads(text)["state"].dtype == np.float64  # the library itself reads it
    forged = '{"__numpy__": "", "dtype": "|O", "shape": [0]}'
    with pytest.raises(WireFormatError, match="refusing"):
        json_loads(forged)


def test_request_is_what_oft_reads() -> None:
    model = loopback_counting_model(chunk=8)
    with loopback_oft_server(model) as server, RemotePolicy(server.uri) as client:
        client.select_action(observation(0.25))
    request = server.requests[0]
    assert set(request) == {"full_image", "wrist_image", "state", "instruction"}
    assert request["full_image"].shape == (224, 224, 3) and request["full_image"].dtype == np.uint8
    assert request["wrist_image"].shape == (224, 224, 3)
    assert request["state"].dtype == np.float64 and request["state"].shape == (8,)
    assert request["instruction"] == "put the bowl on the plate"
    upright = observation()["observation.images.agentview"]
    np.testing.assert_array_equal(  # mirrored, as OFT's LIBERO client turns raw frames
        OftObservationMapping(size=128)(observation())["full_image"], upright[:, ::-1]
    )


def test_every_action_of_a_chunk_runs_before_the_next_request() -> None:
    model = loopback_counting_model(chunk=8)
    with loopback_oft_server(model) as server, RemotePolicy(server.uri) as client:
        client.reset()
        actions = [client.select_action(observation(step)) for step in range(20)]
        client.end_episode(EpisodeOutcome(success=True, steps=20))
    assert model.requests == 3  # steps 0, 8, 16
    assert [a[0] for a in actions] == [0] * 8 + [1] * 8 + [2] * 4
    assert [a[1] for a in actions] == list(range(8)) * 2 + [0, 1, 2, 3]
    assert [a[2] for a in actions] == [0] * 8 + [8] * 8 + [16] * 4
    assert all(a[-1] == 1.0 for a in actions)  # gripper 0 in OFT's convention: close


def test_error_body_is_an_error_outcome_and_the_next_rollout_goes_on() -> None:
    with (
        loopback_oft_server(loopback_counting_model()) as server,
        RemotePolicy(server.uri) as client,
    ):
        bad = run_rollout(_Scene("explode"), client, (0.0, 0.0), seed=1)  # type: ignore[arg-type]
        good = run_rollout(_Scene("fine"), client, (0.0, 0.0), seed=1)  # type: ignore[arg-type]
    assert bad.error is not None and 'answered "error"' in bad.error and not bad.failed
    assert good.error is None and good.success and good.steps == 12


def test_double_encoded_requests_are_answered_in_kind() -> None:
    import http.client

    with loopback_oft_server(loopback_counting_model(chunk=2)) as server:
        body = json_numpy.dumps(
            {
                "encoded": json_numpy.dumps(
                    {
                        "full_image": np.zeros((224, 224, 3), np.uint8),
                        "state": np.zeros(8),
                        "instruction": "x",
                    }
                )
            }
        )
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
        conn.request("POST", "/act", body=body, headers={"Content-Type": "application/json"})
        text = conn.getresponse().read()
        conn.close()
    answer = json_loads(text)
    assert isinstance(answer, str)  # double-encoded: a JSON string of JSON
    assert np.asarray(json_loads(answer)).shape == (2, 7)


def test_a_chunk_wider_than_the_action_is_an_error() -> None:
    with (
        loopback_oft_server(loopback_counting_model(dim=8)) as server,
        pytest.raises(RemotePolicyError, match="8-d actions, the scene takes 7-d"),
    ):
        RemotePolicy(server.uri).select_action(observation())


def test_a_dropped_keep_alive_connection_is_reopened() -> None:
    model = loopback_counting_model(chunk=2)
    with (
        loopback_oft_server(model, drop_every=2) as server,
        RemotePolicy(server.uri, backoff=0.01) as client,
    ):
        actions = [client.select_action(observation(step)) for step in range(12)]
    assert model.requests == 6 and len(actions) == 12
    assert [a[0] for a in actions] == [r for r in range(6) for _ in range(2)]
    assert client.stats.reconnects == 2 and server.connections == 3


def test_no_server_is_a_clear_error() -> None:
    with loopback_oft_server(loopback_counting_model()) as server:
        uri = server.uri
    with pytest.raises(RemotePolicyError, match=f"no policy server at {uri}"):
        RemotePolicy(uri, connect_timeout=0.3).select_action(observation())


def test_lockstep_slots_are_in_flight_together() -> None:
    model = loopback_counting_model(chunk=4)
    with loopback_oft_server(model) as server:
        client = open_policy(server.uri.removesuffix("/act"))  # /act is the default path
        for slot in range(4):
            client.reset_slot(slot)
        rounds = [
            client.select_actions({s: observation(10 * s + step) for s in range(4)})
            for step in range(6)
        ]
        client.close()
    assert model.requests == 8  # each slot asks at its steps 0 and 4
    for s in range(4):
        assert [r[s][1] for r in rounds] == [0, 1, 2, 3, 0, 1]
        assert [r[s][2] for r in rounds] == [10 * s] * 4 + [10 * s + 4] * 2
