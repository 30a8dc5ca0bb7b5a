"""LoRA fine-tuning with peft on a real (small) LeRobot ACT: frozen base, saved adapter, reload."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.errors import PbsInputError

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def _weights(path: Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    return load_file(str(path / "model.safetensors"))


def test_finetune_trains_only_the_adapter(
    tiny_base: Path, tiny_dataset: Path, tmp_path: Path
) -> None:
    from pytest_pbs.mitigation.finetune import FinetuneSettings, adapter_base_path, finetune

    before = _weights(tiny_base)
    out = tmp_path / "adapter"
    settings = FinetuneSettings(steps=30, batch_size=8, mix=0.0, lr=5e-3, rank=4, alpha=8)
    summary = finetune(tiny_base, [tiny_dataset], out, settings, log=lambda line: None)
    assert (out / "adapter_config.json").is_file()
    assert (out / "adapter_model.safetensors").is_file()
    assert (out / "policy_preprocessor.json").is_file()
    config = json.loads((out / "adapter_config.json").read_text())
    assert config["r"] == 4 and config["lora_alpha"] == 8
    assert set(config["target_modules"]) == {"linear1", "linear2", "out_proj"}
    assert adapter_base_path(out) == tiny_base.resolve()
    assert json.loads((out / "config.json").read_text())["use_peft"] is True
    assert 0 < summary.trainable_parameters < summary.total_parameters / 10
    # the base checkpoint is untouched
    after = _weights(tiny_base)
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_mixing_needs_the_original_data(
    tiny_base: Path, tiny_dataset: Path, tmp_path: Path
) -> None:
    from pytest_pbs.mitigation.finetune import FinetuneSettings, finetune

    with pytest.raises(PbsInputError, match=r"--mix 0\.3 needs --original"):
        finetune(tiny_base, [tiny_dataset], tmp_path / "a", FinetuneSettings(mix=0.3))
    with pytest.raises(PbsInputError, match="not a LeRobot checkpoint"):
        finetune(tmp_path, [tiny_dataset], tmp_path / "b", FinetuneSettings(mix=0.0))


def test_collect_from_a_manifest_resumes(tmp_path: Path) -> None:
    from pytest_pbs.mitigation.collect import collect_from_manifest
    from pytest_pbs.report.manifest import read_manifest, write_manifest

    cells = [
        {
            "row": 6,
            "col": 0,
            "region": 1,
            "bounds": [-0.26, -0.19, 0.19, 0.26],
            "quota": 3,
            "collected": 0,
            "missing": 3,
        }
    ]
    positions = [
        {
            "id": i + 1,
            "x": -0.22 + 0.01 * i,
            "y": 0.22,
            "seed": 10 + i,
            "cell": [6, 0],
            "region": 1,
            "k": i,
            "collected": False,
        }
        for i in range(3)
    ]
    manifest = {
        "kind": "pytest-pbs demo-collection manifest",
        "workspace": [-0.26, 0.2, -0.26, 0.26],
        "grid": 7,
        "version": 1,
        "scene": "tabletop",
        "instruction": "put the red cube in the bowl",
        "policy": None,
        "regions": [],
        "cells": cells,
        "positions": positions,
        "missing": 3,
        "n_demos": 3,
    }
    path = tmp_path / "m.manifest.json"
    write_manifest(manifest, path)
    out = tmp_path / "demos"
    # collect one position, as if the run had been interrupted after it
    partial = dict(manifest, positions=positions[:1])
    write_manifest(partial, tmp_path / "first.manifest.json")
    first = collect_from_manifest(tmp_path / "first.manifest.json", out, log=lambda s: None)
    assert first.collected == 1
    positions[0]["collected"] = True
    write_manifest(dict(manifest, positions=positions), path)
    second = collect_from_manifest(path, out, log=lambda s: None)
    assert second.already == 1 and second.collected == 2 and not second.unsuccessful
    assert read_manifest(path)["missing"] == 0

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    assert LeRobotDataset("pytest-pbs/demos", root=out).num_episodes == 3


def test_collect_without_a_scene_points_to_lerobot_record(tmp_path: Path) -> None:
    from pytest_pbs.mitigation.collect import collect_from_manifest
    from pytest_pbs.report.manifest import write_manifest

    path = tmp_path / "real.manifest.json"
    write_manifest(
        {
            "kind": "pytest-pbs demo-collection manifest",
            "workspace": [-0.26, 0.2, -0.26, 0.26],
            "grid": 7,
            "version": 1,
            "scene": None,
            "positions": [],
            "cells": [],
            "regions": [],
            "missing": 0,
        },
        path,
    )
    with pytest.raises(PbsInputError, match="lerobot-record"):
        collect_from_manifest(path, tmp_path / "d")


def test_a_loaded_adapter_is_really_applied(
    tiny_base: Path, tiny_dataset: Path, tmp_path: Path
) -> None:
    import torch

    from pytest_pbs.mitigation.finetune import (
        FinetuneSettings,
        finetune,
        load_adapter_for_inference,
        load_base_for_training,
    )
    from pytest_pbs.sim import load_scene

    out = tmp_path / "adapter"
    finetune(
        tiny_base,
        [tiny_dataset],
        out,
        FinetuneSettings(steps=40, batch_size=8, mix=0.0, lr=1e-2),
        log=lambda line: None,
    )
    scene = load_scene("tabletop")
    observation = scene.reset((0.15, 0.2), 3)
    scene.close()
    batch = {
        "observation.images.front": torch.as_tensor(observation["observation.images.front"])
        .permute(2, 0, 1)[None]
        .float()
        / 255.0,
        "observation.state": torch.as_tensor(observation["observation.state"])[None],
    }
    actions = []
    for policy, pre, _post in (
        load_base_for_training(tiny_base),
        load_adapter_for_inference(out),
    ):
        policy.eval()
        with torch.no_grad():
            actions.append(policy.predict_action_chunk(pre(dict(batch))).numpy())
    assert actions[0].shape == actions[1].shape
    assert not np.allclose(actions[0], actions[1], atol=1e-4), "the adapter changed nothing"


def test_load_policy_accepts_an_adapter_folder(
    tiny_base: Path, tiny_dataset: Path, tmp_path: Path
) -> None:
    from pytest_pbs.mitigation.finetune import FinetuneSettings, finetune
    from pytest_pbs.policies.lerobot_policy import load_policy
    from pytest_pbs.run.rollout import run_rollout
    from pytest_pbs.sim import load_scene

    out = tmp_path / "adapter"
    finetune(
        tiny_base,
        [tiny_dataset],
        out,
        FinetuneSettings(steps=5, batch_size=4, mix=0.0),
        log=lambda line: None,
    )
    scene = load_scene("tabletop")
    try:
        policy = load_policy(out, scene=scene)
        result = run_rollout(scene, policy, (0.15, 0.2), seed=1, horizon=15)
    finally:
        scene.close()
    assert result.error is None and result.steps == 15
