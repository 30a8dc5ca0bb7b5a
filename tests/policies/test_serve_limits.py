"""``pytest-pbs serve`` bounds its frames by what an observation needs, and tells a client what
failed without a traceback or the server's paths."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("msgpack")

from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.remote import RemotePolicy, RemotePolicyError
from pytest_pbs.policies.serve import OpenpiPolicyServer

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
BUNDLED = ROOT / "examples" / "checkpoints" / "act_tabletop"


class synthetic_shaped_infer:
    """An openpi-style policy reading a 64 x 64 camera and a 4-d state; ``fail_with`` set: its
    ``infer`` raises that."""

    input_shapes: ClassVar = {"observation.images.front": (3, 64, 64), "observation.state": (4,)}

    def __init__(self, fail_with: Exception | None = None) -> None:
        self.fail_with = fail_with

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        if self.fail_with is not None:
            raise self.fail_with
        return {"actions": np.zeros((2, 7))}


def _observation(side: int) -> dict[str, Any]:
    return {
        "observation.images.agentview": np.zeros((side, side, 3), dtype=np.uint8),
        "observation.state": np.zeros(8, dtype=np.float32),
        "task": "t",
    }


def test_the_default_limit_is_what_the_observations_need() -> None:
    from pytest_pbs.policies.serve_safety import LIBERO_OBSERVATION_BYTES, frame_limit

    with OpenpiPolicyServer(synthetic_shaped_infer(), max_batch=8) as server:
        assert server.max_frame_bytes == frame_limit(synthetic_shaped_infer.input_shapes, 8)
    # LIBERO's two 224 px images dominate a 64 px camera; 8 of them, twice over, 64 KiB slack
    assert server.max_frame_bytes == 2 * 8 * LIBERO_OBSERVATION_BYTES + 64 * 1024
    assert server.max_frame_bytes < 6 * 2**20


def test_a_frame_larger_than_the_observation_needs_is_refused_before_it_is_read() -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from pytest_pbs.policies.remote.openpi_wire import packb

    with OpenpiPolicyServer(synthetic_shaped_infer()) as server:
        big = packb({"observation/image": np.zeros(server.max_frame_bytes + 1, dtype=np.uint8)})
        with connect(server.uri, compression=None, max_size=None) as raw:
            raw.recv(timeout=5)  # metadata
            raw.send(big)
            with pytest.raises(ConnectionClosed) as info:
                raw.recv(timeout=5)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1009
        # a client with a normal observation still gets its answer
        client = RemotePolicy(
            server.uri, mapping=lambda o: {"x": np.zeros(3)}, retries=0, replan_steps="chunk"
        )
        assert client.select_action(_observation(64)).shape == (7,)
        client.close()


def test_the_limit_is_configurable_and_a_client_is_told_why() -> None:
    with OpenpiPolicyServer(synthetic_shaped_infer(), max_frame_bytes=4096) as server:
        client = RemotePolicy(server.uri, retries=0)
        with pytest.raises(RemotePolicyError, match=r"too large \(websocket close 1009"):
            client.select_action(_observation(64))  # 224 x 224 images: more than 4 KiB
        client.close()
    with pytest.raises(PbsInputError, match="max_frame_bytes"):
        OpenpiPolicyServer(synthetic_shaped_infer(), max_frame_bytes=0)


def test_a_batch_larger_than_max_batch_is_refused() -> None:
    from websockets.sync.client import connect

    from pytest_pbs.policies.remote import BATCH_KEY
    from pytest_pbs.policies.remote.openpi_wire import packb

    with (
        OpenpiPolicyServer(synthetic_shaped_infer(), max_batch=2) as server,
        connect(server.uri, compression=None, max_size=None) as raw,
    ):
        raw.recv(timeout=5)
        raw.send(packb({BATCH_KEY: [{"x": 1}] * 3}))
        answer = raw.recv(timeout=5)
    assert isinstance(answer, str) and "at most max_batch=2" in answer


def test_a_client_gets_one_line_without_traceback_or_server_paths(tmp_path: Path) -> None:
    secret = tmp_path / "private" / "checkpoints" / "act_tabletop"
    failing = synthetic_shaped_infer(PbsInputError(f"policy '{secret}' does not fit the scene"))
    with OpenpiPolicyServer(failing) as server:
        client = RemotePolicy(server.uri, retries=0)
        with pytest.raises(RemotePolicyError) as info:
            client.select_action(_observation(64))
        client.close()
    message = str(info.value)
    assert "PbsInputError: policy '.../act_tabletop' does not fit the scene" in message
    assert str(tmp_path) not in message and "Traceback" not in message
    assert "File " not in message


def test_client_error_cuts_absolute_paths_only() -> None:
    from pytest_pbs.policies.serve_safety import client_error, public_name

    text = client_error(ValueError("no /a/b/c.json; key observation/image at ws://h:1/x"))
    assert text == "ValueError: no .../c.json; key observation/image at ws://h:1/x"
    assert public_name("/abs/where/act_tabletop") == "act_tabletop"
    assert public_name("lerobot:/abs/where/act_tabletop/") == "act_tabletop"
    assert public_name("loopback_servers:loopback_openpi_infer").startswith("loopback_servers:")


def test_only_loopback_hosts_count_as_private() -> None:
    from pytest_pbs.commands.serve import _loopback

    assert _loopback("127.0.0.1") and _loopback("::1") and _loopback("localhost")
    assert not _loopback("0.0.0.0") and not _loopback("10.1.2.3") and not _loopback("gpu-box")


def test_serve_rejects_a_bad_frame_limit() -> None:
    from pytest_pbs.cli import main

    assert main(["serve", "loopback_servers:loopback_openpi_infer", "--max-frame-mb", "0"]) == 2


@pytest.mark.slow
@pytest.mark.skipif(not (BUNDLED / "config.json").is_file(), reason="no bundled checkpoint")
def test_serve_names_a_checkpoint_by_its_folder_only() -> None:
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "pytest_pbs.cli", "serve", str(BUNDLED), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        while line and not line.startswith("serving "):  # lerobot prints as it loads
            line = proc.stdout.readline()
        uri = line.split(" at ")[1].split()[0]
        with RemotePolicy(uri) as client:
            metadata = client.metadata
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert metadata["policy"] == "act_tabletop"
    assert str(BUNDLED.parent) not in repr(metadata)


class synthetic_UnboundServer:  # a test double: it never opens a socket
    """Stands in for the openpi server so that the non-loopback warning can be checked without
    binding anything but loopback on this machine."""

    max_frame_bytes = 2**20
    uri = "ws://0.0.0.0:8000"

    def __init__(self, policy: object, **options: object) -> None:
        self.options = options

    def serve_forever(self) -> None:
        raise KeyboardInterrupt

    def stop(self) -> None:
        pass


def test_serving_on_a_non_loopback_host_warns_before_it_serves(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import pytest_pbs.policies.serve as serve_module
    from pytest_pbs.cli import main

    monkeypatch.setattr(serve_module, "OpenpiPolicyServer", synthetic_UnboundServer)
    monkeypatch.setattr(serve_module, "load_served_policy", lambda spec, **kwargs: object())
    assert main(["serve", "some:policy", "--host", "0.0.0.0"]) == 0
    err = capsys.readouterr().err
    assert "warning: serving on 0.0.0.0, not loopback" in err and "no authentication" in err
    assert main(["serve", "some:policy", "--host", "127.0.0.1"]) == 0
    assert "warning" not in capsys.readouterr().err
