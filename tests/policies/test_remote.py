"""The openpi websocket adapter against a local server speaking the same protocol, on loopback."""

from __future__ import annotations

import pickle
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

msgpack = pytest.importorskip("msgpack")
pytest.importorskip("websockets")

from pytest_pbs.errors import PbsInputError  # noqa: E402
from pytest_pbs.policies.remote import (  # noqa: E402
    LiberoObservationMapping,
    RemotePolicy,
    RemotePolicyError,
    parse_ws_uri,
    resize_with_pad,
    to_openpi_observation,
)
from pytest_pbs.policies.remote.openpi_wire import WireFormatError, packb, unpackb  # noqa: E402
from pytest_pbs.policies.serve import (  # noqa: E402
    LocalPolicyInfer,
    OpenpiPolicyServer,
    from_openpi_observation,
)
from pytest_pbs.run.rollout import run_rollout  # noqa: E402

CHUNK = 10


class LiberoShapedPolicy:
    """Test double: an openpi-style policy with LIBERO's shapes (224 images, 8-d state,
    7-d actions in chunks of 10). Action ``i`` of a chunk is ``[request, i, state[0], 0...]``,
    so the tests can tell which chunk and which step an action came from."""

    def __init__(self, fail_on: str | None = None) -> None:
        self.requests = 0
        self.fail_on = fail_on
        self.seen: list[dict[str, Any]] = []

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        if obs.get("prompt") == self.fail_on:
            raise ValueError("synthetic server-side failure")
        assert obs["observation/image"].shape == (224, 224, 3)
        assert obs["observation/wrist_image"].dtype == np.uint8
        assert obs["observation/state"].shape == (8,)
        self.seen.append(obs)
        actions = np.zeros((CHUNK, 7))
        actions[:, 0] = self.requests
        actions[:, 1] = np.arange(CHUNK)
        actions[:, 2] = obs["observation/state"][0]
        self.requests += 1
        return {"actions": actions}


def libero_observation(step: float = 0.0, prompt: str = "put the bowl on the plate") -> dict:
    rng = np.random.default_rng(0)
    return {
        "observation.state": np.full(8, step, dtype=np.float32),
        "observation.images.agentview": rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
        "observation.images.robot0_eye_in_hand": rng.integers(0, 255, (128, 128, 3), np.uint8),
        "task": prompt,
    }


@pytest.fixture
def served() -> Iterator[tuple[OpenpiPolicyServer, LiberoShapedPolicy]]:
    policy = LiberoShapedPolicy(fail_on="explode")
    with OpenpiPolicyServer(policy, metadata={"model": "toy", "action_horizon": CHUNK}) as srv:
        yield srv, policy


# ---------------------------------------------------------------------- wire format
def test_codec_round_trip_and_openpi_bytes() -> None:
    message = {
        "a": np.arange(6, dtype=np.float32).reshape(2, 3),
        "img": np.zeros((4, 4, 3), dtype=np.uint8),
        "s": np.int64(3),
        "nested": [np.array([True, False]), {"x": 1.5}],
        "prompt": "pick",
    }
    out = unpackb(packb(message))
    assert out["a"].dtype == np.float32 and out["a"].shape == (2, 3)
    np.testing.assert_array_equal(out["a"], message["a"])
    assert out["img"].dtype == np.uint8
    assert out["s"] == 3 and isinstance(out["s"], np.int64)
    np.testing.assert_array_equal(out["nested"][0], [True, False])
    assert out["prompt"] == "pick"
    # Byte for byte what openpi_client.msgpack_numpy writes: bin keys, dtype.str, shape list.
    array = np.arange(6, dtype="<f4").reshape(2, 3)
    expected = msgpack.packb(
        {b"__ndarray__": True, b"data": array.tobytes(), b"dtype": "<f4", b"shape": [2, 3]},
        use_bin_type=True,
    )
    assert packb(array) == expected
    # Text keys (another client's spelling) decode too.
    text_keys = msgpack.packb(
        {"__ndarray__": True, "data": array.tobytes(), "dtype": "<f4", "shape": [2, 3]}
    )
    np.testing.assert_array_equal(unpackb(text_keys), array)


def test_codec_refuses_what_could_carry_code() -> None:
    with pytest.raises(WireFormatError, match="dtype object"):
        packb({"x": np.array([object()], dtype=object)})
    with pytest.raises(WireFormatError, match="cannot encode"):
        packb({"x": {1, 2}})
    forged = msgpack.packb(
        {b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}, use_bin_type=True
    )
    with pytest.raises(WireFormatError, match="refusing"):
        unpackb(forged)
    with pytest.raises(WireFormatError):
        unpackb(b"\xc1 not msgpack")


# ---------------------------------------------------------------------- protocol
def test_metadata_frame_comes_first(served) -> None:
    from websockets.sync.client import connect

    srv, _ = served
    with connect(srv.uri, compression=None, max_size=None) as raw:
        first = raw.recv(timeout=5)
        assert isinstance(first, bytes)
        metadata = unpackb(first)
        assert {k: metadata[k] for k in ("model", "action_horizon")} == {
            "model": "toy",
            "action_horizon": CHUNK,
        }
        assert metadata["capabilities"]["batch"] is True
    with RemotePolicy(srv.uri) as client:
        assert client.metadata["model"] == "toy"


def test_action_chunks_and_replanning(served) -> None:
    srv, policy = served
    with RemotePolicy(srv.uri, replan_steps=5) as client:
        client.reset()
        actions = [client.select_action(libero_observation(step)) for step in range(12)]
    assert policy.requests == 3  # steps 0, 5, 10 ask; the rest come from the chunk
    assert [a[0] for a in actions] == [0] * 5 + [1] * 5 + [2] * 2
    assert [a[1] for a in actions] == [0, 1, 2, 3, 4] * 2 + [0, 1]
    assert [a[2] for a in actions] == [0] * 5 + [5] * 5 + [10] * 2  # replanned on fresh obs
    assert all(a.shape == (7,) for a in actions)
    assert client.stats.inferences == 3 and client.stats.actions == 12
    assert client.stats.server > 0  # openpi's server_timing came back


def test_reset_drops_the_rest_of_a_chunk(served) -> None:
    srv, policy = served
    with RemotePolicy(srv.uri, replan_steps=5) as client:
        client.select_action(libero_observation())
        client.reset()
        client.select_action(libero_observation())
    assert policy.requests == 2


def test_libero_observation_mapping() -> None:
    obs = libero_observation(prompt="open the drawer")
    mapped = LiberoObservationMapping()(obs)
    assert set(mapped) == {
        "observation/image",
        "observation/wrist_image",
        "observation/state",
        "prompt",
    }
    assert mapped["observation/image"].shape == (224, 224, 3)
    assert mapped["observation/image"].dtype == np.uint8
    assert mapped["observation/state"].dtype == np.float64  # as openpi's LIBERO client sends it
    assert mapped["prompt"] == "open the drawer"
    # Mirrored left-right (openpi's 180-degree turn of robosuite's bottom-up raw frame).
    marker = np.zeros((128, 128, 3), np.uint8)
    marker[:, :10] = 255  # a bright band on the left of the upright image
    obs["observation.images.agentview"] = marker
    image = LiberoObservationMapping()(obs)["observation/image"]
    assert image[:, -5:].mean() > 200 and image[:, :5].mean() < 10
    with pytest.raises(PbsInputError, match="8-d state"):
        LiberoObservationMapping()({**obs, "observation.state": np.zeros(9, np.float32)})
    no_wrist = {k: v for k, v in obs.items() if "eye_in_hand" not in k}
    assert LiberoObservationMapping()(no_wrist)["observation/wrist_image"].max() == 0


def test_resize_with_pad_keeps_aspect_ratio() -> None:
    wide = np.full((50, 100, 3), 200, np.uint8)
    out = resize_with_pad(wide, 224, 224)
    assert out.shape == (224, 224, 3)
    assert out[:50].max() == 0 and out[-50:].max() == 0  # black bars above and below
    assert out[112, 112].min() == 200


def test_bad_addresses() -> None:
    for uri in ("http://host:8000", "ws://host", "host:8000", "ws://:8000"):
        with pytest.raises(PbsInputError, match="websocket address"):
            parse_ws_uri(uri)
    assert parse_ws_uri("ws://gpu-box:8000") == "ws://gpu-box:8000"


def test_no_server_is_a_clear_error() -> None:
    with OpenpiPolicyServer(LiberoShapedPolicy()) as srv:
        uri = srv.uri
    client = RemotePolicy(uri, connect_timeout=0.3)
    with pytest.raises(RemotePolicyError, match="no policy server"):
        client.select_action(libero_observation())


# ---------------------------------------------------------------------- errors
def test_server_error_arrives_as_text_frame(served) -> None:
    from websockets.sync.client import connect

    srv, _ = served
    with connect(srv.uri, compression=None, max_size=None) as raw:
        raw.recv(timeout=5)
        raw.send(packb(LiberoObservationMapping()(libero_observation(prompt="explode"))))
        answer = raw.recv(timeout=5)
    assert isinstance(answer, str) and "synthetic server-side failure" in answer
    with RemotePolicy(srv.uri) as client:
        with pytest.raises(RemotePolicyError, match="synthetic server-side failure"):
            client.select_action(libero_observation(prompt="explode"))
        # The client reconnects afterwards: the server closed only that connection.
        assert client.select_action(libero_observation()).shape == (7,)


class _FakeScene:
    """Test double: a LIBERO-shaped scene (8-d state, two 128 px cameras), no physics."""

    horizon = 20

    def __init__(self, prompt: str) -> None:
        self.prompt = prompt
        self.t = 0

    def reset(self, distractor_xy: Any, seed: int) -> dict:
        self.t = 0
        return libero_observation(0, self.prompt)

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        self.t += 1
        return libero_observation(self.t, self.prompt), self.t >= 12

    def success(self) -> bool:
        return self.t >= 12


def test_server_error_is_an_error_outcome_of_the_rollout(served) -> None:
    srv, _ = served
    with RemotePolicy(srv.uri) as client:
        bad = run_rollout(_FakeScene("explode"), client, (0.0, 0.0), seed=1)  # type: ignore[arg-type]
        good = run_rollout(_FakeScene("fine"), client, (0.0, 0.0), seed=1)  # type: ignore[arg-type]
    assert bad.error is not None and "RemotePolicyError" in bad.error
    assert not bad.failed and not bad.success
    assert good.error is None and good.success and good.steps == 12


def test_no_pickle_on_the_wire(served, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("pickle was used")

    for name in ("dumps", "loads", "dump", "load"):
        monkeypatch.setattr(pickle, name, refuse)
    monkeypatch.setattr(pickle, "Pickler", refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)
    srv, _ = served
    with RemotePolicy(srv.uri, replan_steps=5) as client:
        for step in range(7):
            client.select_action(libero_observation(step))
    assert client.stats.inferences == 2


def test_the_default_replanning_follows_the_advertised_action_horizon(served) -> None:
    srv, policy = served  # its metadata says action_horizon = CHUNK
    with RemotePolicy(srv.uri) as client:
        for step in range(CHUNK + 1):
            client.select_action(libero_observation(step))
    assert client.replan_steps == CHUNK and policy.requests == 2  # steps 0 and CHUNK
    with RemotePolicy(srv.uri, replan_steps=5) as client:  # said explicitly: kept
        for step in range(CHUNK + 1):
            client.select_action(libero_observation(step))
    assert client.replan_steps == 5 and policy.requests == 2 + 3  # steps 0, 5, 10


# ---------------------------------------------------------------------- local policies
def test_key_conversion_round_trip() -> None:
    obs = libero_observation()
    back = from_openpi_observation(to_openpi_observation(obs))
    assert set(back) == set(obs)
    for key in obs:
        if isinstance(obs[key], np.ndarray):
            np.testing.assert_array_equal(back[key], obs[key])


@pytest.mark.sim
def test_tabletop_expert_served_matches_direct() -> None:
    """The whole path with a real scene: the tabletop expert behind the server, over loopback,
    makes the same rollout as the expert called directly."""
    pytest.importorskip("mujoco")
    from pytest_pbs.sim import load_scene

    scene = load_scene("tabletop", image_size=32)
    try:
        position = (0.12, -0.10)
        direct = run_rollout(scene, scene.expert(), position, seed=3)
        served_expert = LocalPolicyInfer(scene.expert(), chunk_size=1)
        with OpenpiPolicyServer(served_expert) as srv:
            client = RemotePolicy(
                srv.uri, mapping=to_openpi_observation, replan_steps=1, action_dim=None
            )
            with client:
                remote = run_rollout(scene, client, position, seed=3)
    finally:
        scene.close()
    assert remote.error is None, remote.error
    assert (remote.success, remote.steps) == (direct.success, direct.steps)
    assert client.stats.inferences == remote.steps
