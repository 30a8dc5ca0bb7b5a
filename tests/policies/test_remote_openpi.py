"""openpi in both directions without the defects found against openpi's own code: metadata
forwarding, /healthz, float32 chunks, LIBERO-format observations to scene-key policies, the
client's handshake errors, chunk checks, float64 state, retries, timeouts, batching."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

pytest.importorskip("msgpack")
pytest.importorskip("websockets")

from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies import EpisodeOutcome, open_policy
from pytest_pbs.policies.remote import (
    LiberoObservationMapping,
    RemoteBatchError,
    RemoteChunkWarning,
    RemotePolicy,
    RemotePolicyError,
    parse_policy_address,
)
from pytest_pbs.policies.remote.openpi_wire import packb, unpackb
from pytest_pbs.policies.serve import (
    LocalPolicyInfer,
    OpenpiPolicyServer,
    fit_observation,
)

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
BUNDLED = ROOT / "examples" / "checkpoints" / "act_tabletop"


def tabletop_observation(step: float = 0.0, size: int = 64) -> dict[str, Any]:
    rng = np.random.default_rng(int(step))
    return {
        "observation.state": np.full(4, step, dtype=np.float32),
        "observation.images.front": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
        "task": "put the red cube in the bowl",
    }


class ChunkPolicy:
    """Test double: openpi-style, answers ``chunk x dim`` actions ``[request, i, state0, ...]``
    and keeps what it saw."""

    def __init__(self, chunk: int = 10, dim: int = 7, metadata: dict | None = None) -> None:
        self.chunk, self.dim = chunk, dim
        self.requests = 0
        self.seen: list[dict[str, Any]] = []
        self.batch_sizes: list[int] = []
        if metadata is not None:
            self.metadata = metadata
        self._lock = threading.Lock()

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            self.seen.append(obs)
            actions = np.zeros((self.chunk, self.dim))
            actions[:, 0] = self.requests
            actions[:, 1] = np.arange(self.chunk)
            actions[:, 2] = np.asarray(obs["observation/state"]).reshape(-1)[0]
            self.requests += 1
        return {"actions": actions}


class BatchingChunkPolicy(ChunkPolicy):
    """Test double with ``infer_batch`` (records the batch sizes it got)."""

    def infer_batch(self, observations: list[dict[str, Any]]) -> list[dict[str, Any]]:
        self.batch_sizes.append(len(observations))
        return [self.infer(o) for o in observations]


@pytest.fixture
def chunk_server() -> Iterator[tuple[OpenpiPolicyServer, ChunkPolicy]]:
    policy = ChunkPolicy(metadata={"reset_pose": [0.1, 0.2], "model": "chunky"})
    with OpenpiPolicyServer(policy, metadata={"served_by": "test"}) as server:
        yield server, policy


# ---------------------------------------------------------------------- server side
def test_first_frame_forwards_the_policys_own_metadata(chunk_server) -> None:
    server, _ = chunk_server
    with RemotePolicy(server.uri) as client:
        metadata = client.metadata
    assert metadata["reset_pose"] == [0.1, 0.2] and metadata["model"] == "chunky"
    assert metadata["served_by"] == "test"
    assert metadata["capabilities"] == {
        "batch": True,
        "max_batch": 1,
        "max_wait_ms": 0.0,
        "infer_batch": False,
        "seed": False,  # a plain policy: only a LeRobot checkpoint takes per-request seeds
    }


def test_healthz_answers_200(chunk_server) -> None:
    server, _ = chunk_server
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as answer:
        assert answer.status == 200
        assert answer.read() == b"OK\n"


def test_chunks_travel_as_float32(chunk_server) -> None:
    from websockets.sync.client import connect

    server, _ = chunk_server
    with connect(server.uri, compression=None, max_size=None) as raw:
        raw.recv(timeout=5)
        raw.send(packb(LiberoObservationMapping()(libero_like_observation())))
        answer = unpackb(raw.recv(timeout=5))
    assert answer["actions"].dtype == np.float32
    assert answer["actions"].shape == (10, 7)
    assert set(answer["server_timing"]) >= {"infer_ms"}


def libero_like_observation(step: float = 0.0) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    return {
        "observation.state": np.full(8, step, dtype=np.float32),
        "observation.images.agentview": rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
        "task": "pick",
    }


def test_client_sends_state_as_float64(chunk_server) -> None:
    server, policy = chunk_server
    with RemotePolicy(server.uri) as client:
        client.select_action(libero_like_observation(0.5))
    state = policy.seen[0]["observation/state"]
    assert state.dtype == np.float64 and state.shape == (8,)


class SceneKeyPolicy:
    """Test double: a plain policy trained on the tabletop's own keys (as a LeRobot checkpoint
    declares them in ``input_shapes``); keeps the observations it got."""

    input_shapes: ClassVar = {"observation.images.front": (3, 64, 64), "observation.state": (4,)}

    def __init__(self) -> None:
        self.seen: list[dict[str, Any]] = []

    def reset(self) -> None:
        pass

    def select_action(self, observation: dict[str, Any]) -> np.ndarray:
        self.seen.append(observation)
        return np.zeros(4)


def test_libero_format_reaches_a_scene_key_policy_upright() -> None:
    policy = SceneKeyPolicy()
    marker = np.zeros((64, 64, 3), np.uint8)
    marker[:, :8] = 255  # a bright band on the left of the upright image
    obs = {**tabletop_observation(), "observation.images.front": marker}
    mapping = LiberoObservationMapping(image_camera="front", state_dim=None)
    sent = mapping(obs)
    assert sent["observation/image"][:, -5:].mean() > 200  # mirrored on the wire, as openpi
    with (
        OpenpiPolicyServer(policy) as server,
        RemotePolicy(server.uri, mapping=mapping, action_dim=4, replan_steps=1) as client,
    ):
        client.select_action(obs)
    got = policy.seen[0]
    assert set(got) >= {"observation.images.front", "observation.state"}
    image = got["observation.images.front"]
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8
    assert image[:, :6].mean() > 200 and image[:, 10:].mean() < 20  # upright again


def test_keys_that_do_not_fit_name_both_sides() -> None:
    policy = SceneKeyPolicy()
    with (
        OpenpiPolicyServer(policy) as server,
        RemotePolicy(server.uri, action_dim=4) as client,
        pytest.raises(RemotePolicyError) as info,
    ):
        client.select_action(libero_like_observation())  # 8-d state, 128 px agentview
    message = str(info.value)
    assert "observation.state is (8,), expected (4,)" in message
    assert (
        "It expects" in message and "arrived" in message and "observation.images.front" in message
    )


def test_fit_observation_keeps_keys_that_already_fit() -> None:
    obs = {"observation.images.front": np.zeros((64, 64, 3), np.uint8), "observation.state": 1}
    assert fit_observation(obs, {"observation.images.front": (3, 64, 64)}) == obs
    with pytest.raises(PbsInputError, match="missing"):
        fit_observation({}, {"observation.images.front": (3, 64, 64)})


# ---------------------------------------------------------------------- client side
class _RawServer:
    """Test double: a websocket server whose handler the test writes."""

    def __init__(self, handler: Any, process_request: Any = None) -> None:
        from websockets.sync.server import serve

        self._server = serve(
            handler,
            "127.0.0.1",
            0,
            compression=None,
            max_size=None,
            process_request=process_request,
        )
        self.port = int(self._server.socket.getsockname()[1])
        self.uri = f"ws://127.0.0.1:{self.port}"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def __enter__(self) -> _RawServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._thread.join(timeout=5)


@pytest.mark.slow
def test_a_server_without_first_frame_is_a_remote_policy_error() -> None:
    def silent(conn: Any) -> None:
        time.sleep(2.0)

    with _RawServer(silent) as server:
        client = RemotePolicy(server.uri, timeout=0.3)
        with pytest.raises(RemotePolicyError, match=f"at {server.uri}.*no metadata frame"):
            client.select_action(libero_like_observation())


def test_a_refused_handshake_is_a_remote_policy_error() -> None:
    from http import HTTPStatus

    def refuse(connection: Any, request: Any) -> Any:
        return connection.respond(HTTPStatus.FORBIDDEN, "no\n")

    with _RawServer(lambda conn: None, process_request=refuse) as server:
        client = RemotePolicy(server.uri, timeout=2)
        with pytest.raises(RemotePolicyError, match=f"at {server.uri} refused the websocket"):
            client.select_action(libero_like_observation())


def test_a_chunk_wider_than_the_action_is_an_error() -> None:
    with (
        OpenpiPolicyServer(ChunkPolicy(dim=8)) as server,
        RemotePolicy(server.uri) as client,
        pytest.raises(RemotePolicyError, match="8-d actions, the scene takes 7-d"),
    ):
        client.select_action(libero_like_observation())


def test_a_chunk_shorter_than_the_horizon_warns_and_is_executed_whole() -> None:
    policy = ChunkPolicy(chunk=3)
    with (
        OpenpiPolicyServer(policy) as server,
        RemotePolicy(server.uri, replan_steps=5) as client,
        pytest.warns(RemoteChunkWarning, match="chunk of 3 actions, shorter than"),
    ):
        actions = [client.select_action(libero_like_observation(s)) for s in range(5)]
    assert [a[1] for a in actions] == [0, 1, 2, 0, 1]
    assert policy.requests == 2


def test_a_dropped_connection_is_reopened_with_backoff() -> None:
    calls = {"n": 0}

    def flaky(conn: Any) -> None:
        conn.send(packb({"model": "flaky"}))
        for _message in conn:
            calls["n"] += 1
            if calls["n"] == 2:
                conn.close()  # the second request loses its connection
                return
            conn.send(packb({"actions": np.zeros((5, 7), np.float32)}))

    with (
        _RawServer(flaky) as server,
        RemotePolicy(server.uri, replan_steps=5, backoff=0.01) as client,
    ):
        for step in range(10):
            client.select_action(libero_like_observation(step))
    assert client.stats.reconnects == 1 and client.stats.inferences == 2 and calls["n"] == 3


def test_a_server_that_keeps_dropping_is_named_after_the_retries() -> None:
    def dropper(conn: Any) -> None:
        conn.send(packb({}))
        conn.recv()
        conn.close()

    with _RawServer(dropper) as server:
        client = RemotePolicy(server.uri, retries=2, backoff=0.01)
        with pytest.raises(RemotePolicyError, match=f"at {server.uri}: connection lost 3 times"):
            client.select_action(libero_like_observation())
    assert client.stats.reconnects == 2


@pytest.mark.slow
def test_a_request_that_times_out_names_the_server() -> None:
    def mute(conn: Any) -> None:
        conn.send(packb({}))
        conn.recv()
        time.sleep(2.0)

    with _RawServer(mute) as server:
        client = RemotePolicy(server.uri, timeout=0.3)
        with pytest.raises(RemotePolicyError, match=f"at {server.uri} gave no answer within 0.3"):
            client.select_action(libero_like_observation())


def test_addresses_of_every_protocol() -> None:
    assert parse_policy_address("ws://gpu:8000") == ("openpi", "ws://gpu:8000")
    assert parse_policy_address("vla-eval://gpu:8000") == ("vla-eval", "ws://gpu:8000")
    assert parse_policy_address("http://gpu:8777/act") == ("oft", "http://gpu:8777/act")
    assert parse_policy_address("http://gpu:8777") == ("oft", "http://gpu:8777/act")
    for bad in ("grpc://gpu:1", "ws://gpu", "gpu:8000", "vla-eval://:8000"):
        with pytest.raises(PbsInputError, match="policy-server address"):
            parse_policy_address(bad)
    with pytest.raises(PbsInputError, match="unknown scheme"):
        open_policy("grpc://gpu:1")
    with pytest.raises(PbsInputError, match="does not exist"):
        open_policy("/no/such/checkpoint")


# ---------------------------------------------------------------------- batching
def _lockstep(client: RemotePolicy, slots: int, steps: int) -> dict[int, list[np.ndarray]]:
    """A small lockstep loop: every slot steps once per round, observations differ by slot."""
    for s in range(slots):
        client.reset_slot(s)
    actions: dict[int, list[np.ndarray]] = {s: [] for s in range(slots)}
    for step in range(steps):
        obs = {s: libero_like_observation(100 * s + step) for s in range(slots)}
        for s, action in client.select_actions(obs).items():
            actions[s].append(action)
    for s in range(slots):
        client.end_slot(s, EpisodeOutcome(success=True, steps=steps))
    return actions


def test_batched_client_sends_one_request_per_round_with_per_slot_replanning() -> None:
    policy = BatchingChunkPolicy(chunk=10)
    with (
        OpenpiPolicyServer(policy, max_batch=8) as server,
        RemotePolicy(server.uri, replan_steps=5) as client,
    ):
        actions = _lockstep(client, slots=3, steps=7)
    assert policy.batch_sizes == [3, 3]  # steps 0 and 5, all three slots in one request
    for s in range(3):
        assert [a[1] for a in actions[s]] == [0, 1, 2, 3, 4, 0, 1]
        assert [a[2] for a in actions[s]] == [100 * s] * 5 + [100 * s + 5] * 2  # own obs


def test_the_client_says_which_slots_will_send_their_next_observation() -> None:
    policy = BatchingChunkPolicy(chunk=10)
    with (
        OpenpiPolicyServer(policy, max_batch=8) as server,
        RemotePolicy(server.uri, replan_steps=3) as client,
    ):
        assert client.reads_next_observation(0)  # a slot never asked for yet
        client.reset_slot(0)
        reads = []
        for step in range(7):
            reads.append(client.reads_next_observation(0))
            client.select_actions({0: libero_like_observation(step)})
    # a new chunk (observation sent) at steps 0, 3 and 6; the steps between read nothing
    assert reads == [True, False, False, True, False, False, True]


def test_server_batches_requests_of_separate_clients() -> None:
    policy = BatchingChunkPolicy(chunk=1)
    with OpenpiPolicyServer(policy, max_batch=4, max_wait_ms=300) as server:
        clients = [RemotePolicy(server.uri, replan_steps=1) for _ in range(4)]
        for c in clients:
            assert c.metadata["capabilities"]["max_batch"] == 4  # connect first
        threads = [
            threading.Thread(target=c.select_action, args=(libero_like_observation(i),))
            for i, c in enumerate(clients)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for c in clients:
            c.close()
    assert sum(policy.batch_sizes) == 4 and max(policy.batch_sizes) > 1
    assert server.batches < 4


def test_one_failing_slot_of_a_batch_leaves_the_others() -> None:
    class FailsOnNegative(BatchingChunkPolicy):
        def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
            if np.asarray(obs["observation/state"])[0] < 0:
                raise ValueError("synthetic failure for a negative state")
            return super().infer(obs)

    with (
        OpenpiPolicyServer(FailsOnNegative(), max_batch=4) as server,
        RemotePolicy(server.uri) as client,
    ):
        obs = {0: libero_like_observation(1), 1: libero_like_observation(-1)}
        with pytest.raises(RemoteBatchError) as info:
            client.select_actions(obs)
    assert set(info.value.errors) == {1} and "synthetic failure" in str(info.value.errors[1])
    assert isinstance(info.value.errors[1], RemotePolicyError)
    assert set(info.value.actions) == {0}


def test_local_policy_metadata_is_forwarded_too() -> None:
    class WithMetadata(SceneKeyPolicy):
        metadata: ClassVar = {"reset_pose": [1.0]}

    wrapped = LocalPolicyInfer(WithMetadata())
    with OpenpiPolicyServer(wrapped) as server, RemotePolicy(server.uri) as client:
        assert client.metadata["reset_pose"] == [1.0]
        assert client.metadata["observation_keys"]["observation.state"] == [4]


# ---------------------------------------------------------------------- the bundled checkpoint
_BATCH_CHECK = """
import numpy as np
from pytest_pbs.policies.lerobot import load_policy
from pytest_pbs.policies.remote import to_openpi_observation
from pytest_pbs.policies.serve import load_served_policy

rng = np.random.default_rng(0)
scene_obs = [
    {"observation.images.front": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
     "observation.state": np.full(4, s / 10, dtype=np.float32), "task": "put the cube in"}
    for s in range(3)
]
served = load_served_policy("%s", num_threads=1)
batched = served.infer_batch([to_openpi_observation(o) for o in scene_obs])
local = load_policy("%s", num_threads=1)
worst_single = worst_local = 0.0
for obs, answer in zip(scene_obs, batched):
    assert answer["actions"].shape == (10, 4), answer["actions"].shape
    alone = served.infer(to_openpi_observation(obs))["actions"]
    local.reset()
    direct = np.stack([local.select_action(obs) for _ in range(10)])
    worst_single = max(worst_single, float(np.abs(answer["actions"] - alone).max()))
    worst_local = max(worst_local, float(np.abs(answer["actions"] - direct).max()))
print(f"max diff batch-vs-single {worst_single:.2e} batch-vs-local {worst_local:.2e}")
assert worst_single < 1e-4 and worst_local < 1e-4
"""


@pytest.mark.slow
def test_served_checkpoint_batches_to_the_same_chunks() -> None:
    """The bundled ACT as ``pytest-pbs serve`` serves it: a batch of three observations gives
    the chunks each gives alone, and those are the local policy's own actions. (In a process
    of its own: importing torchvision after a MuJoCo EGL render in this one can crash it.)"""
    pytest.importorskip("lerobot")
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HF_HUB_OFFLINE": "1"}
    run = subprocess.run(
        [sys.executable, "-c", _BATCH_CHECK % (BUNDLED, BUNDLED)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "max diff batch-vs-single" in run.stdout


_COLLECTOR_CHECK = """
import gc, json
from pytest_pbs.policies.serve import load_served_policy

seen = []

def synthetic_factory():
    seen.append(gc.isenabled())
    return object()

before = gc.get_freeze_count()
load_served_policy("__main__:synthetic_factory")
print(json.dumps({"seen": seen, "frozen": gc.get_freeze_count() > before,
                  "enabled_after": gc.isenabled()}))
"""


def test_the_served_policy_is_built_with_the_collector_paused_then_frozen() -> None:
    # A fresh interpreter: freezing the suite's own process would keep its garbage for good.
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    run = subprocess.run(
        [sys.executable, "-c", _COLLECTOR_CHECK], capture_output=True, text=True, env=env
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert json.loads(run.stdout) == {"seen": [False], "frozen": True, "enabled_after": True}


# ---------------------------------------------------------------------- the CLI
def test_serve_command_serves_a_factory_on_loopback(tmp_path: Path) -> None:
    env = {"PYTHONPATH": f"{ROOT}{':' + str(HERE)}", "PATH": "/usr/bin:/bin"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pytest_pbs.cli",
            "serve",
            "loopback_servers:loopback_openpi_infer",
            "--port",
            "0",
            "--max-batch",
            "4",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env=env,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("serving loopback_servers:loopback_openpi_infer at ws://127.0.0.1:")
        uri = line.split(" at ")[1].split()[0]
        with RemotePolicy(uri, replan_steps=4) as client:
            assert client.metadata["reset_pose"] == [0.0, 0.1, 0.2]
            assert client.metadata["capabilities"]["max_batch"] == 4
            assert client.metadata["served_by"] == "pytest-pbs"
            assert client.select_action(libero_like_observation())[0] == 0
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_serve_command_rejects_what_it_cannot_serve(tmp_path: Path) -> None:
    from pytest_pbs.cli import main

    assert main(["serve", str(tmp_path / "missing")]) == 2
    assert main(["serve", "no_such_module_here:factory"]) == 2
