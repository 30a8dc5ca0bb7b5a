"""Small real artefacts for the mitigation tests: an expert dataset and an untrained ACT."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two scripted-expert episodes of the tabletop scene as a LeRobotDataset."""
    pytest.importorskip("lerobot")
    from pytest_pbs.mitigation.datasets import record_episodes
    from pytest_pbs.sim import load_scene

    scene = load_scene("tabletop")
    root = tmp_path_factory.mktemp("data") / "demos"
    summary = record_episodes(scene, [(0.15, 0.2, 1), (-0.2, 0.2, 2)], root)
    scene.close()
    assert summary.episodes_kept == 2
    return root


@pytest.fixture(scope="session")
def tiny_base(tmp_path_factory: pytest.TempPathFactory, tiny_dataset: Path) -> Path:
    """A small ACT (random init, the dataset's stats) saved with its processors."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.act.processor_act import make_act_pre_post_processors

    dataset: Any = LeRobotDataset("pytest-pbs/demos", root=tiny_dataset)
    config = ACTConfig(
        input_features={
            "observation.images.front": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 84, 84)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
        chunk_size=10,
        n_action_steps=5,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        pretrained_backbone_weights=None,
        device="cpu",
        push_to_hub=False,
    )
    policy = ACTPolicy(config)
    pre, post = make_act_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    out = tmp_path_factory.mktemp("ckpt") / "base"
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out
