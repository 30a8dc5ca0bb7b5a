"""OpenVLA-OFT per deployment, as OFT's own evaluation clients send and execute it
(``experiments/robot/libero/run_libero_eval.py``, ``experiments/robot/aloha/run_aloha_eval.py``):
LIBERO's gripper mapping for LIBERO only; ALOHA's two wrist images, its 14-d actions as sent."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

pytest.importorskip("json_numpy")

from loopback_servers import loopback_oft_server

from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies import open_policy
from pytest_pbs.policies.remote import RemotePolicy, RemoteProtocolError


def aloha_observation() -> dict[str, Any]:
    rng = np.random.default_rng(1)
    return {
        "observation.state": np.linspace(-1, 1, 14).astype(np.float32),
        "observation.images.cam_high": rng.integers(0, 255, (96, 96, 3), dtype=np.uint8),
        "observation.images.cam_left_wrist": np.full((96, 96, 3), 10, dtype=np.uint8),
        "observation.images.cam_right_wrist": np.full((96, 96, 3), 200, dtype=np.uint8),
        "task": "fold the towel",
    }


def libero_observation() -> dict[str, Any]:
    return {
        "observation.state": np.zeros(8, dtype=np.float32),
        "observation.images.agentview": np.zeros((64, 64, 3), dtype=np.uint8),
        "observation.images.robot0_eye_in_hand": np.zeros((64, 64, 3), dtype=np.uint8),
        "task": "put the bowl on the plate",
    }


def _chunk(dim: int, last: float) -> Any:
    def model(obs: dict[str, Any], state: np.ndarray, task: str) -> np.ndarray:
        chunk = np.zeros((4, dim))
        chunk[:, -1] = last
        return chunk

    return model


@pytest.mark.parametrize("how", ["query", "option"])
def test_aloha_sends_both_wrists_and_executes_actions_as_sent(how: str) -> None:
    with loopback_oft_server(_chunk(14, 0.0)) as server:
        if how == "query":
            client = open_policy(server.uri + "?deployment=aloha", action_dim=14)
        else:
            client = RemotePolicy(server.uri, oft_deployment="aloha", action_dim=14)
        action = client.select_action(aloha_observation())
        client.close()
        (request,) = server.requests
    assert action[-1] == 0.0  # LIBERO's mapping would have made it 1.0
    assert list(request) == [
        "full_image",
        "left_wrist_image",
        "right_wrist_image",
        "state",
        "instruction",
    ]  # the order OFT's server reads the wrist images in
    assert request["left_wrist_image"].shape == (224, 224, 3)
    assert int(request["left_wrist_image"][112, 112, 0]) == 10
    assert int(request["right_wrist_image"][112, 112, 0]) == 200
    assert request["state"].shape == (14,)


def test_libero_stays_the_default_with_its_gripper_mapping() -> None:
    with loopback_oft_server(_chunk(7, 0.0)) as server:
        client = RemotePolicy(server.uri)
        action = client.select_action(libero_observation())
        client.close()
        (request,) = server.requests
    assert client.deployment is not None and client.deployment.name == "libero"
    assert action[-1] == 1.0  # 0 (closed in OFT's convention) -> LIBERO's +1
    assert list(request) == ["full_image", "wrist_image", "state", "instruction"]


def test_an_aloha_scene_without_two_more_cameras_is_refused() -> None:
    observation = aloha_observation()
    del observation["observation.images.cam_right_wrist"]
    del observation["observation.images.cam_left_wrist"]
    with loopback_oft_server(_chunk(14, 0.0)) as server:
        client = RemotePolicy(server.uri + "?deployment=aloha", action_dim=14)
        with pytest.raises(PbsInputError, match="2 wrist images"):
            client.select_action(observation)
        client.close()


def test_a_14_d_answer_to_the_libero_deployment_names_the_option() -> None:
    with loopback_oft_server(_chunk(14, 0.0)) as server:
        client = RemotePolicy(server.uri)
        with pytest.raises(RemoteProtocolError, match=r"14-d actions.*oft_deployment="):
            client.select_action(libero_observation())
        client.close()


def test_an_unknown_deployment_is_refused() -> None:
    with pytest.raises(PbsInputError, match=r"unknown OpenVLA-OFT deployment 'bridge'"):
        RemotePolicy("http://127.0.0.1:8777/act?deployment=bridge")
