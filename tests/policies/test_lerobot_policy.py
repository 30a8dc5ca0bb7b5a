"""The LeRobot policy adapter: loading checks (fast) and the shipped checkpoint in the scene."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError

CHECKPOINT = Path(__file__).resolve().parents[2] / "examples" / "checkpoints" / "act_tabletop"
IMAGE_SIZE = 64


def test_missing_path_is_named(tmp_path: Path) -> None:
    from pytest_pbs.policies.lerobot import load_policy

    missing = tmp_path / "nope"
    with pytest.raises(PbsInputError, match="does not exist") as info:
        load_policy(missing)
    assert str(missing) in str(info.value)


def test_file_is_not_a_checkpoint(tmp_path: Path) -> None:
    from pytest_pbs.policies.lerobot import load_policy

    file = tmp_path / "model.pt"
    file.write_bytes(b"")
    with pytest.raises(PbsInputError, match="not a directory"):
        load_policy(file)


def test_folder_without_config_is_not_a_checkpoint(tmp_path: Path) -> None:
    from pytest_pbs.policies.lerobot import load_policy

    with pytest.raises(PbsInputError, match=r"not a LeRobot checkpoint: it has no config\.json"):
        load_policy(tmp_path)


def test_config_without_type_is_rejected(tmp_path: Path) -> None:
    from pytest_pbs.policies.lerobot import load_policy

    (tmp_path / "config.json").write_text(json.dumps({"hidden_size": 3}))
    with pytest.raises(PbsInputError, match="no 'type'"):
        load_policy(tmp_path)


def test_checkpoint_without_processors_is_rejected(tmp_path: Path) -> None:
    from pytest_pbs.policies.lerobot import load_policy

    (tmp_path / "config.json").write_text(json.dumps({"type": "act"}))
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(PbsInputError, match=r"policy_preprocessor\.json"):
        load_policy(tmp_path)


def test_missing_lerobot_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pytest_pbs.policies import lerobot

    for name in ("config.json", "model.safetensors", "policy_preprocessor.json"):
        (tmp_path / name).write_text(json.dumps({"type": "act"}))
    (tmp_path / "policy_postprocessor.json").write_text("{}")
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "lerobot" else real(name, *a),
    )
    with pytest.raises(PbsMissingExtraError, match=r"pytest-pbs\[lerobot\]"):
        lerobot.load_policy(tmp_path)


# ---------------------------------------------------------------------- shipped checkpoint
needs_checkpoint = pytest.mark.skipif(
    not (CHECKPOINT / "config.json").is_file(), reason="bundled checkpoint not trained yet"
)


@pytest.fixture(scope="module")
def scene64():  # type: ignore[no-untyped-def]
    from pytest_pbs.sim import load_scene  # sets MUJOCO_GL before mujoco is imported

    pytest.importorskip("mujoco")

    scene = load_scene("tabletop", image_size=IMAGE_SIZE)
    yield scene
    scene.close()


@pytest.fixture(scope="module")
def bundled(scene64):  # type: ignore[no-untyped-def]
    pytest.importorskip("lerobot")
    from pytest_pbs.policies.lerobot import load_policy

    os.environ["HF_HUB_OFFLINE"] = "1"
    return load_policy(CHECKPOINT, scene=scene64, num_threads=1)


@pytest.mark.sim
@needs_checkpoint
def test_shipped_checkpoint_loads_offline_and_acts(bundled, scene64) -> None:  # type: ignore[no-untyped-def]
    from pytest_pbs.policies import Policy
    from pytest_pbs.run.rollout import run_rollout

    assert isinstance(bundled, Policy)
    assert bundled.input_shapes == {
        "observation.images.front": (3, IMAGE_SIZE, IMAGE_SIZE),
        "observation.state": (4,),
    }
    observation = scene64.reset((-0.22, 0.22), 1)
    bundled.reset()
    action = bundled.select_action(observation)
    assert action.shape == (4,) and action.dtype == np.float64 and np.all(np.isfinite(action))
    result = run_rollout(scene64, bundled, (-0.22, 0.22), seed=3, horizon=30)
    assert result.error is None and result.steps == 30


@pytest.mark.sim
@needs_checkpoint
def test_chunked_actions_match_lerobot_select_action(bundled, scene64) -> None:  # type: ignore[no-untyped-def]
    # The adapter's own action queue must return what policy.select_action would.
    import torch

    observation = scene64.reset((-0.22, 0.22), 2)
    bundled.reset()
    ours = [bundled.select_action(observation) for _ in range(3)]
    bundled.policy.reset()
    batch = bundled.preprocessor(bundled._batch(observation))
    with torch.inference_mode():
        theirs = [
            bundled.postprocessor(bundled.policy.select_action(batch)).numpy().reshape(-1)
            for _ in range(3)
        ]
    np.testing.assert_allclose(np.array(ours), np.array(theirs), rtol=1e-5, atol=1e-6)


@pytest.mark.sim
@needs_checkpoint
def test_mismatched_image_shape_names_both_sides(bundled) -> None:  # type: ignore[no-untyped-def]
    from pytest_pbs.sim import load_scene

    scene = load_scene("tabletop", image_size=32)
    try:
        with pytest.raises(PbsInputError) as info:
            bundled.check_scene(scene)
    finally:
        scene.close()
    message = str(info.value)
    assert "(3, 64, 64)" in message and "(3, 32, 32)" in message
    assert "observation.images.front" in message and "scene 'tabletop'" in message


@pytest.mark.sim
@needs_checkpoint
def test_missing_camera_key_names_both_sides(bundled, scene64) -> None:  # type: ignore[no-untyped-def]
    observation = scene64.reset(None, 0)
    observation["observation.images.wrist"] = observation.pop("observation.images.front")
    with pytest.raises(PbsInputError) as info:
        bundled.check_observation(observation)
    message = str(info.value)
    assert "observation.images.front (3, 64, 64): missing" in message
    assert "observation.images.wrist" in message


def test_init_exports_maps_names_to_submodules_only_for_import_only_inits(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from pytest_pbs.policies.lerobot.imports import init_exports as _init_exports

    plain = tmp_path / "plain.py"
    plain.write_text(
        '"""Doc."""\nfrom .core import A, B as C\nfrom .pipeline import D\n'
        '__all__ = ["A", "C", "D"]\n'
    )
    assert _init_exports(str(plain)) == {"A": "core", "C": "core", "D": "pipeline"}
    busy = tmp_path / "busy.py"
    busy.write_text("from .core import A\nREGISTRY = {}\n")
    assert _init_exports(str(busy)) == {}  # anything else: the whole __init__ runs on demand
    assert _init_exports(str(tmp_path / "missing.py")) == {}


@needs_checkpoint
@pytest.mark.parametrize(
    "folder",
    [
        CHECKPOINT,
        CHECKPOINT.parents[1] / "libero" / "checkpoints" / "act_libero_spatial0",
        CHECKPOINT.parents[1] / "libero" / "checkpoints" / "act_libero_spatial0_far",
    ],
    ids=["tabletop", "libero", "libero_far"],
)
def test_policy_config_is_the_one_from_pretrained_reads(folder: Path) -> None:
    # read_policy_config decodes config.json with draccus directly, skipping the argument
    # parser PreTrainedConfig.from_pretrained builds: the object must be the same.
    pytest.importorskip("lerobot")
    from pytest_pbs.policies.lerobot import import_policy_class, read_policy_config

    import_policy_class("act")  # registers ACTConfig, as loading a checkpoint does first
    from lerobot.configs.policies import PreTrainedConfig

    config = read_policy_config(folder)
    assert type(config).__name__ == "ACTConfig"
    assert config == PreTrainedConfig.from_pretrained(str(folder))


@needs_checkpoint
def test_policy_config_that_draccus_cannot_decode_fails_as_from_pretrained_does(
    tmp_path: Path,
) -> None:
    pytest.importorskip("lerobot")
    from pytest_pbs.policies.lerobot import load_checkpoint

    folder = tmp_path / "ckpt"
    folder.mkdir()
    raw = json.loads((CHECKPOINT / "config.json").read_text())
    raw["chunk_size"] = "many"  # not an int
    (folder / "config.json").write_text(json.dumps(raw))
    with pytest.raises(PbsInputError, match=r"config\.json could not be parsed") as info:
        load_checkpoint(folder)
    assert "chunk_size" in str(info.value) or "many" in str(info.value)
