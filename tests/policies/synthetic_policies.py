"""Test doubles: LeRobot policies that *sample*, built here with random weights.

``untrained_diffusion_checkpoint`` writes a real lerobot 0.4 ``DiffusionPolicy`` (DDPM, the
tabletop's 64 x 64 camera and 4-d state and action) as a ``save_pretrained`` folder with its
processors: untrained, so its actions mean nothing, but it draws its noise exactly where a
trained one does (the initial sample and every denoising step). It stands in until a trained
diffusion checkpoint of the tabletop ships with the examples.

``synthetic_noisy_policy`` wraps a loaded policy so that its chunks add noise drawn from
torch's *global* generator: the kind of sampling the adapter cannot route, which it must run
per slot under a seeded generator.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

IMAGE_KEY = "observation.images.front"


def untrained_diffusion_checkpoint(
    folder: Path, n_obs_steps: int = 2, image_hw: tuple[int, int] = (64, 64), seed: int = 0
) -> Path:
    """Write an untrained (random-weight) diffusion policy checkpoint into ``folder``."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

    torch.manual_seed(seed)
    config = DiffusionConfig(
        input_features={
            IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, *image_hw)),
            "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        n_obs_steps=n_obs_steps,
        horizon=16,
        n_action_steps=8,
        down_dims=(32, 64),
        diffusion_step_embed_dim=32,
        spatial_softmax_num_keypoints=8,
        num_inference_steps=10,
        noise_scheduler_type="DDPM",
        crop_shape=None,
        pretrained_backbone_weights=None,
        device="cpu",
    )
    policy = DiffusionPolicy(config)
    stats = {
        IMAGE_KEY: {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
        "observation.state": {"min": -torch.ones(4), "max": torch.ones(4)},
        "action": {"min": -torch.ones(4), "max": torch.ones(4)},
    }
    preprocessor, postprocessor = make_diffusion_pre_post_processors(config, dataset_stats=stats)
    folder.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(folder)
    preprocessor.save_pretrained(folder)
    postprocessor.save_pretrained(folder)
    return folder


class _RenamedConfig:
    """``config`` under another policy type."""

    type = "synthetic_noisy"

    def __init__(self, config: Any) -> None:
        self._config = config

    def __getattr__(self, name: str) -> Any:
        return getattr(self._config, name)


class synthetic_noisy_policy:
    """A loaded lerobot policy whose chunks get ``0.1 * torch.randn`` added (the global
    generator), under a policy type the adapter knows nothing about."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.config = _RenamedConfig(inner.config)

    def reset(self) -> None:
        self.inner.reset()

    def predict_action_chunk(self, batch: dict[str, Any]) -> Any:
        import torch

        chunk = self.inner.predict_action_chunk(batch)
        return chunk + 0.1 * torch.randn(chunk.shape)

    def select_action(self, batch: dict[str, Any]) -> Any:
        return self.predict_action_chunk(batch)[:, 0]
