"""Train a small *sampling* policy: LeRobot's DiffusionPolicy on the bundled scene's demos.

The same demonstrations as the bundled ACT (``examples/collect_demos.py``, exported to a
``.npz`` by ``examples/train_policy.py export``), a DiffusionPolicy that draws its action chunks
from noise: the rollout's outcome depends on the random numbers it is given, which is what the
per-rollout seeding of sampling policies is tested with. Kept small for CI: ResNet-18 (the
smallest backbone lerobot's DiffusionConfig accepts: it refuses any but ResNets), a U-Net of
``(32, 64, 128)`` channels, one observation step, DDIM with 10 denoising steps at inference.

Stages::

    python examples/train_diffusion.py train --npz .pbs/train/demos.npz --raw .pbs/train/diff_raw \\
        --device cuda --seed 0
    python examples/train_diffusion.py package --npz .pbs/train/demos.npz \\
        --raw .pbs/train/diff_raw --out examples/checkpoints/diffusion_tabletop

``train`` writes fp16 shards of the EMA weights, the config and a summary (a GPU machine returns
files of limited size); ``package`` turns them into the shipped ``save_pretrained`` folder (fp16
weights, lerobot's diffusion pre/post-processors with the dataset's stats).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_policy import ACTION_KEY, IMAGE_KEY, STATE_KEY, _stats_from

#: Model and optimisation settings of the shipped diffusion checkpoint.
DIFFUSION_DEFAULTS: dict[str, Any] = {
    "n_obs_steps": 1,
    "horizon": 16,
    "n_action_steps": 8,
    "resize_shape": [96, 96],
    "down_dims": [32, 64, 128],
    "kernel_size": 5,
    "n_groups": 8,
    "diffusion_step_embed_dim": 64,
    "spatial_softmax_num_keypoints": 32,
    "noise_scheduler_type": "DDIM",
    "num_train_timesteps": 100,
    "num_inference_steps": 10,
    "lr": 3e-4,
    "weight_decay": 1e-6,
    "warmup_steps": 500,
    "batch_size": 64,
    "steps": 12000,
    "grad_clip": 10.0,
    "ema_decay": 0.999,
}


def make_diffusion_config(image_hw: tuple[int, int], device: str, settings: dict[str, Any]) -> Any:
    """The DiffusionConfig of a policy trained here (no pretrained backbone: offline).

    Parameters
    ----------
    image_hw
        Camera image ``(height, width)``.
    device
        ``"cpu"`` or ``"cuda"``.
    settings
        Values of :data:`DIFFUSION_DEFAULTS`, possibly overridden.
    """
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    resize = settings["resize_shape"]
    return DiffusionConfig(
        input_features={
            IMAGE_KEY: PolicyFeature(type=FeatureType.VISUAL, shape=(3, *image_hw)),
            STATE_KEY: PolicyFeature(type=FeatureType.STATE, shape=(4,)),
        },
        output_features={ACTION_KEY: PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
        n_obs_steps=settings["n_obs_steps"],
        horizon=settings["horizon"],
        n_action_steps=settings["n_action_steps"],
        resize_shape=None if resize is None else tuple(resize),
        crop_shape=None,
        vision_backbone="resnet18",
        pretrained_backbone_weights=None,
        use_group_norm=True,
        spatial_softmax_num_keypoints=settings["spatial_softmax_num_keypoints"],
        down_dims=tuple(settings["down_dims"]),
        kernel_size=settings["kernel_size"],
        n_groups=settings["n_groups"],
        diffusion_step_embed_dim=settings["diffusion_step_embed_dim"],
        noise_scheduler_type=settings["noise_scheduler_type"],
        num_train_timesteps=settings["num_train_timesteps"],
        num_inference_steps=settings["num_inference_steps"],
        optimizer_lr=settings["lr"],
        optimizer_weight_decay=settings["weight_decay"],
        device=device,
        push_to_hub=False,
    )


def _chunk_index(episodes: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """For every frame, the frame indices of its action chunk (padded with the episode's last
    frame) and which of them are padding."""
    n = len(episodes)
    ends = np.zeros(n, dtype=np.int64)
    for ep in np.unique(episodes):
        idx = np.flatnonzero(episodes == ep)
        ends[idx] = idx[-1]
    raw = np.arange(n)[:, None] + np.arange(horizon)[None, :]
    return np.minimum(raw, ends[:, None]), raw > ends[:, None]


def _set_determinism(device: str, seed: int, deterministic: bool) -> None:
    import torch

    torch.manual_seed(seed)
    if device.startswith("cuda") and deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False
        torch.use_deterministic_algorithms(True, warn_only=True)


class _Ema:
    """Exponential moving average of a module's floating-point parameters and buffers."""

    def __init__(self, module: Any, decay: float) -> None:
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in module.state_dict().items()}
        self._names = [k for k, v in self.shadow.items() if v.dtype.is_floating_point]

    def update(self, module: Any, step: int) -> None:
        import torch

        decay = min(self.decay, (1 + step) / (10 + step))
        state = module.state_dict()
        with torch.no_grad():
            shadow = [self.shadow[k] for k in self._names]
            torch._foreach_mul_(shadow, decay)
            torch._foreach_add_(shadow, [state[k].detach() for k in self._names], alpha=1 - decay)
            for name, value in state.items():
                if not value.dtype.is_floating_point:
                    self.shadow[name].copy_(value)


def _batch(data: dict[str, Any], idx: Any, cfg: dict[str, Any]) -> dict[str, Any]:
    frames = data["images"][idx].permute(0, 3, 1, 2).float() / 255.0
    return {
        IMAGE_KEY: frames[:, None],  # (B, n_obs_steps = 1, C, H, W)
        STATE_KEY: data["states"][idx][:, None],
        ACTION_KEY: data["actions"][data["chunk_index"][idx]],
        "action_is_pad": data["chunk_pad"][idx],
    }


def train(
    npz: Path,
    out: Path,
    device: str = "cpu",
    seed: int = 0,
    settings: dict[str, Any] | None = None,
    log_every: int = 500,
    deterministic: bool = True,
    max_seconds: float | None = None,
    stop_at: int | None = None,
) -> dict[str, Any]:
    """Train a DiffusionPolicy on ``npz``; write fp16 shards of its EMA weights to ``out``.

    Parameters
    ----------
    npz
        Output of ``train_policy.py export``.
    out
        Folder for the raw output (``config.json``, ``shard-*.safetensors``, summary).
    device
        ``"cpu"`` or ``"cuda"``.
    seed
        Seeds torch (noise, timesteps, initial weights) and the batch sampler.
    settings
        Overrides of :data:`DIFFUSION_DEFAULTS`.
    log_every
        Print the loss every this many steps.
    deterministic
        On CUDA, deterministic kernels (the same weights from the same seed on the same GPU).
    max_seconds
        Safety stop: end training early after this many seconds (the summary says so).
    stop_at
        End after this many steps of the schedule planned for ``settings["steps"]`` (replays a
        run that ``max_seconds`` ended: the shipped checkpoint stopped at step 6273 of 12000).

    Returns
    -------
    dict
        Training summary (steps, wall time, final loss, parameters).
    """
    import torch

    from pytest_pbs.policies.lerobot_policy import import_policy_class

    DiffusionPolicy = import_policy_class("diffusion")
    from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

    cfg = dict(DIFFUSION_DEFAULTS, **(settings or {}))
    _set_determinism(device, seed, deterministic)
    rng = np.random.default_rng(seed)
    raw = np.load(npz)
    n, height, width, _ = raw["images"].shape
    chunk_index, chunk_pad = _chunk_index(raw["episodes"], cfg["horizon"])
    data = {
        "images": torch.as_tensor(raw["images"]).to(device),
        "states": torch.as_tensor(raw["states"]).to(device),
        "actions": torch.as_tensor(raw["actions"]).to(device),
        "chunk_index": torch.as_tensor(chunk_index).to(device),
        "chunk_pad": torch.as_tensor(chunk_pad).to(device),
    }
    config = make_diffusion_config((int(height), int(width)), device, cfg)
    policy = DiffusionPolicy(config).to(device)
    policy.train()
    preprocessor, _ = make_diffusion_pre_post_processors(config, dataset_stats=_stats_from(raw))
    optimizer = torch.optim.AdamW(
        policy.parameters(),
        lr=cfg["lr"],
        betas=(0.95, 0.999),
        weight_decay=cfg["weight_decay"],
        fused=device.startswith("cuda"),
    )
    scheduler = _warmup_cosine(optimizer, cfg["warmup_steps"], cfg["steps"])
    ema = _Ema(policy, cfg["ema_decay"])
    params = sum(p.numel() for p in policy.parameters())
    print(f"diffusion: {params / 1e6:.2f} M parameters, {n} frames, device {device}", flush=True)
    start = time.perf_counter()
    losses: list[float] = []
    step = 0
    last = cfg["steps"] if stop_at is None else min(stop_at, cfg["steps"])
    while step < last:
        step += 1
        idx = torch.as_tensor(rng.integers(0, n, cfg["batch_size"])).to(device)
        loss, _ = policy.forward(preprocessor(_batch(data, idx, cfg)))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg["grad_clip"])
        optimizer.step()
        scheduler.step()
        ema.update(policy, step)
        losses.append(float(loss.detach()))
        if step % log_every == 0:
            rate = step / (time.perf_counter() - start)
            print(f"step {step:6d}  loss {np.mean(losses[-log_every:]):.4f}  {rate:.1f} steps/s")
        if max_seconds is not None and time.perf_counter() - start > max_seconds:
            print(f"stopping early at step {step} (--max-seconds {max_seconds})", flush=True)
            break
    policy.load_state_dict(ema.shadow)
    summary = {
        "policy": "diffusion",
        "steps": step,
        "planned_steps": cfg["steps"],
        "seed": seed,
        "device": device,
        "gpu": torch.cuda.get_device_name() if device.startswith("cuda") else None,
        "torch": torch.__version__,
        "deterministic": deterministic,
        "wall_time_s": round(time.perf_counter() - start, 1),
        "final_loss": float(np.mean(losses[-log_every:])),
        "parameters": params,
        "frames": int(n),
        "episodes": len(np.unique(raw["episodes"])),
        "settings": cfg,
        "weights": "EMA of the training weights",
    }
    _write_raw(policy, out, summary)
    return summary


def _warmup_cosine(optimizer: Any, warmup: int, total: int) -> Any:
    """Linear warm-up then cosine decay to 0 (lerobot's diffusion preset, diffusers' formula)."""
    import math

    import torch

    def factor(step: int) -> float:
        if step < warmup:
            return step / max(1, warmup)
        progress = (step - warmup) / max(1, total - warmup)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * progress)))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _write_raw(policy: Any, out: Path, summary: dict[str, Any], limit: int = 12_000_000) -> None:
    """The config, the weights as fp16 shards of at most ``limit`` bytes, and the summary."""
    from safetensors.torch import save_file

    out.mkdir(parents=True, exist_ok=True)
    policy.config.save_pretrained(out)
    shards: list[dict[str, Any]] = [{}]
    size = 0
    for name, tensor in policy.state_dict().items():
        half = tensor.detach().to("cpu")
        half = (half.half() if half.is_floating_point() else half).contiguous()
        nbytes = half.numel() * half.element_size()
        if size + nbytes > limit and shards[-1]:
            shards.append({})
            size = 0
        shards[-1][name] = half
        size += nbytes
    for i, shard in enumerate(shards):
        save_file(shard, str(out / f"shard-{i:02d}.safetensors"))
    (out / "train_summary.json").write_text(json.dumps(summary, indent=1))


def package(raw: Path, npz: Path, out: Path) -> Path:
    """Turn a raw output of :func:`train` into the shipped checkpoint (fp16 + processors).

    Parameters
    ----------
    raw
        Folder written by :func:`train` (``config.json``, shards, summary).
    npz
        The training arrays (for the dataset stats the processors normalise with).
    out
        The checkpoint folder to write (``examples/checkpoints/diffusion_tabletop``).
    """
    from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors
    from safetensors.torch import load_file

    from pytest_pbs.policies.lerobot_policy import import_policy_class, read_policy_config

    config = read_policy_config(raw)
    config.device = "cpu"
    policy = import_policy_class("diffusion")(config)
    state: dict[str, Any] = {}
    for shard in sorted(raw.glob("shard-*.safetensors")):
        state.update(load_file(str(shard)))
    policy.load_state_dict(state, strict=True)
    policy.to("cpu").half()
    preprocessor, postprocessor = make_diffusion_pre_post_processors(
        policy.config, dataset_stats=_stats_from(np.load(npz))
    )
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    preprocessor.save_pretrained(out)
    postprocessor.save_pretrained(out)
    (out / "train_summary.json").write_text((raw / "train_summary.json").read_text())
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("stage", choices=["train", "package"])
    parser.add_argument("--npz", type=Path, default=Path(".pbs/train/demos.npz"))
    parser.add_argument("--raw", type=Path, default=Path(".pbs/train/diffusion_raw"))
    parser.add_argument("--out", type=Path, default=Path("examples/checkpoints/diffusion_tabletop"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=DIFFUSION_DEFAULTS["steps"])
    parser.add_argument("--batch-size", type=int, default=DIFFUSION_DEFAULTS["batch_size"])
    parser.add_argument("--settings", type=json.loads, default={}, help="JSON overrides")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--max-seconds", type=float, default=None)
    parser.add_argument("--stop-at", type=int, default=None, help="end after this step")
    args = parser.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.stage == "train":
        settings = {"steps": args.steps, "batch_size": args.batch_size, **args.settings}
        summary = train(
            args.npz,
            args.raw,
            args.device,
            args.seed,
            settings,
            max_seconds=args.max_seconds,
            stop_at=args.stop_at,
        )
        print(summary)
    else:
        print(package(args.raw, args.npz, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
