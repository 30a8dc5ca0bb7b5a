"""Train the bundled policy: LeRobot's ACT (vision + state) on scripted-expert demonstrations.

Three stages, each reproducible from a seed:

1. ``collect`` -- scripted-expert demonstrations in the bundled scene, written as a
   LeRobotDataset (``examples/collect_demos.py``: the orange look-alike cube is in every demo, but
   always out of the way of the task).
2. ``export`` -- the dataset read back through ``LeRobotDataset(repo_id, root=...)`` and saved
   as plain arrays (uint8 images, states, actions, episode index) plus the dataset's own
   normalisation stats in one compressed ``.npz``: a machine without lerobot's data stack (a
   bare GPU box) can train from it.
3. ``train`` -- ``lerobot.policies.act.ACTPolicy`` with lerobot's ACT pre-processor (the same
   normaliser the checkpoint ships), L1 loss on action chunks, AdamW; CPU or CUDA. Writes a
   ``save_pretrained`` directory (fp16 weights, config, pre/post-processor with stats) loadable
   offline with ``ACTPolicy.from_pretrained(path)``.

Usage (CPU, everything)::

    MUJOCO_GL=egl python examples/train_policy.py all --work .pbs/train \\
        --out examples/checkpoints/act_tabletop

``train --device cuda`` runs stage 3 on a GPU; ``package`` turns a raw training output into the
shipped directory (fp16, processors) on a machine that has lerobot.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

IMAGE_KEY = "observation.images.front"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
REPO_ID = "pytest-pbs/tabletop-demos"

#: Model and optimisation settings of the bundled checkpoint (see examples/README.md).
DEFAULTS: dict[str, Any] = {
    "chunk_size": 20,
    "n_action_steps": 10,
    "dim_model": 128,
    "n_heads": 8,
    "dim_feedforward": 512,
    "n_encoder_layers": 2,
    "n_decoder_layers": 1,
    "use_vae": False,
    "dropout": 0.1,
    "lr": 1e-4,
    "weight_decay": 1e-4,
    "batch_size": 64,
    "steps": 12000,
    "grad_clip": 10.0,
}


# ---------------------------------------------------------------------------------- export
def export_arrays(root: Path, npz: Path, repo_id: str = REPO_ID) -> dict[str, Any]:
    """Read the LeRobotDataset at ``root`` and save its frames and stats to ``npz``.

    Parameters
    ----------
    root
        Dataset folder written by ``examples/collect_demos.py``.
    npz
        Output file (compressed).
    repo_id
        The dataset's repo id.

    Returns
    -------
    dict
        Frame and episode counts.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from pytest_pbs.mitigation.data import read_frames

    dataset = LeRobotDataset(repo_id, root=root)
    arrays = read_frames(root, repo_id)  # the same reader the LoRA fine-tune uses
    n = arrays.n
    images = arrays.images[IMAGE_KEY]
    _, height, width, _ = images.shape
    states, actions, episodes = arrays.states, arrays.actions, arrays.episodes
    frames = np.asarray(dataset.hf_dataset.with_format(None)["frame_index"], dtype=np.int64)
    stats: dict[str, np.ndarray] = {}
    for key in (IMAGE_KEY, STATE_KEY, ACTION_KEY):
        for name in ("mean", "std", "min", "max"):
            stats[f"stats::{key}::{name}"] = np.asarray(dataset.meta.stats[key][name], np.float32)
    npz.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        npz,
        images=images,
        states=states,
        actions=actions,
        episodes=episodes,
        frames=frames,
        fps=np.int64(dataset.fps),
        **stats,
    )
    return {"frames": n, "episodes": int(episodes.max()) + 1, "image": [height, width]}


# ---------------------------------------------------------------------------------- train
def _stats_from(data: Any) -> dict[str, dict[str, Any]]:
    import torch

    stats: dict[str, dict[str, Any]] = {}
    for name in data.files:
        if name.startswith("stats::"):
            _, key, stat = name.split("::")
            stats.setdefault(key, {})[stat] = torch.as_tensor(data[name])
    return stats


def make_config(
    image_hw: tuple[int, int],
    device: str,
    settings: dict[str, Any],
    image_key: str = IMAGE_KEY,
    state_dim: int = 4,
    action_dim: int = 4,
) -> Any:
    """The ACT configuration of a policy trained here (no pretrained backbone: offline).

    Parameters
    ----------
    image_hw
        Camera image ``(height, width)``.
    device
        ``"cpu"`` or ``"cuda"``.
    settings
        Values of :data:`DEFAULTS` (or a scene's own defaults), possibly overridden.
    image_key
        Feature name of the camera image.
    state_dim, action_dim
        Sizes of the state and the action (4 and 4 for the tabletop, 8 and 7 for LIBERO).
    """
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig

    return ACTConfig(
        input_features={
            image_key: PolicyFeature(type=FeatureType.VISUAL, shape=(3, *image_hw)),
            STATE_KEY: PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
        },
        output_features={ACTION_KEY: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        chunk_size=settings["chunk_size"],
        n_action_steps=settings["n_action_steps"],
        dim_model=settings["dim_model"],
        n_heads=settings["n_heads"],
        dim_feedforward=settings["dim_feedforward"],
        n_encoder_layers=settings["n_encoder_layers"],
        n_decoder_layers=settings["n_decoder_layers"],
        use_vae=settings["use_vae"],
        dropout=settings["dropout"],
        pretrained_backbone_weights=None,
        optimizer_lr=settings["lr"],
        optimizer_lr_backbone=settings["lr"],
        optimizer_weight_decay=settings["weight_decay"],
        device=device,
        push_to_hub=False,
    )


def train(
    npz: Path,
    out: Path,
    device: str = "cpu",
    seed: int = 0,
    settings: dict[str, Any] | None = None,
    log_every: int = 250,
    threads: int | None = None,
    shard: bool = False,
    max_seconds: float | None = None,
    time_budget: float | None = None,
    shift: int = 0,
    init: Path | None = None,
    image_key: str = IMAGE_KEY,
    defaults: dict[str, Any] | None = None,
    deterministic: bool = False,
) -> dict[str, Any]:
    """Train ACT from the arrays in ``npz``; write the raw policy to ``out`` (``save_pretrained``).

    Parameters
    ----------
    npz
        Output of :func:`export_arrays`.
    out
        Folder for ``policy.save_pretrained`` (fp32, no processors; see :func:`package`).
    device
        ``"cpu"`` or ``"cuda"``.
    seed
        Seeds torch and the batch sampler.
    settings
        Overrides of :data:`DEFAULTS`.
    log_every
        Print the loss every this many steps.
    threads
        ``torch.set_num_threads`` on CPU.
    shard
        Also write the weights as fp16 shards of at most 12 MB and drop the fp32 file (for
        machines that return files of limited size); :func:`package` reads either form.
    max_seconds
        Safety stop: end training early after this many seconds (the summary says so).
    time_budget
        Fit the run into about this many seconds: after :data:`PROBE_STEPS` steps the speed
        measured so far sets the number of steps (at most the planned ones) and the cosine
        schedule is stretched or shrunk to it.
    shift
        Random-shift augmentation: each training image is padded by ``shift`` pixels (edge
        replicated) and cropped back at a random offset (0: none).
    init
        A raw output of an earlier run to continue from (its weights; a fresh optimiser and
        schedule); the summary records the earlier run's summary.
    image_key
        Feature name of the camera image in the policy's inputs.
    defaults
        Settings that ``settings`` overrides (default :data:`DEFAULTS`).
    deterministic
        On CUDA, deterministic kernels (cuDNN, cuBLAS workspace, torch's deterministic
        algorithms): the same weights from the same seed on the same GPU and software.

    Returns
    -------
    dict
        Training summary (steps, wall time, final loss, parameters).
    """
    import torch

    from pytest_pbs.policies.lerobot_policy import import_policy_class

    # ACT's own modules only (a GPU machine's transformers or a missing PyAV do not matter).
    ACTPolicy = import_policy_class("act")
    from lerobot.policies.act.processor_act import make_act_pre_post_processors

    cfg = dict(DEFAULTS if defaults is None else defaults, **(settings or {}))
    previous = None if init is None else json.loads((init / "train_summary.json").read_text())
    torch.manual_seed(seed)
    if threads:
        torch.set_num_threads(threads)
    if device.startswith("cuda"):
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        if deterministic:
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.backends.cudnn.deterministic = True
            torch.backends.cudnn.benchmark = False
            torch.use_deterministic_algorithms(True, warn_only=True)
    rng = np.random.default_rng(seed)
    data = np.load(npz)
    images = torch.as_tensor(data["images"]).to(device)  # N H W 3 uint8
    states = torch.as_tensor(data["states"]).to(device)
    actions = torch.as_tensor(data["actions"]).to(device)
    episodes = data["episodes"]
    n, height, width, _ = images.shape
    stats = _stats_from(data)

    # Index of each frame's chunk: frames t .. t+chunk-1 of the same episode, padded at the end.
    chunk = cfg["chunk_size"]
    ends = np.zeros(n, dtype=np.int64)
    for ep in np.unique(episodes):
        idx = np.flatnonzero(episodes == ep)
        ends[idx] = idx[-1]
    offsets = np.arange(chunk)[None, :]
    raw = np.arange(n)[:, None] + offsets
    pad = raw > ends[:, None]
    chunk_index = torch.as_tensor(np.minimum(raw, ends[:, None])).to(device)
    chunk_pad = torch.as_tensor(pad).to(device)

    config = make_config(
        (int(height), int(width)),
        device,
        cfg,
        image_key=image_key,
        state_dim=int(states.shape[1]),
        action_dim=int(actions.shape[1]),
    )
    policy = ACTPolicy(config)
    if init is not None:
        policy.load_state_dict(_raw_weights(init), strict=True)
    policy.to(device)
    policy.train()
    preprocessor, _ = make_act_pre_post_processors(config, dataset_stats=stats)
    optimizer = torch.optim.AdamW(
        policy.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"]
    )
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimizer, T_max=cfg["steps"], eta_min=cfg["lr"] * 0.1
    )
    params = sum(p.numel() for p in policy.parameters())
    print(f"ACT: {params / 1e6:.2f} M parameters, {n} frames, device {device}", flush=True)

    start = time.perf_counter()
    losses: list[float] = []
    batch_size = cfg["batch_size"]
    total = cfg["steps"]
    step = 0
    while step < total:
        step += 1
        idx = torch.as_tensor(rng.integers(0, n, batch_size)).to(device)
        frames = images[idx].permute(0, 3, 1, 2).float() / 255.0
        if shift:
            frames = random_shift(frames, shift, rng)
        batch = {
            image_key: frames,
            STATE_KEY: states[idx],
            ACTION_KEY: actions[chunk_index[idx]],
            "action_is_pad": chunk_pad[idx],
        }
        batch = preprocessor(batch)
        loss, _ = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg["grad_clip"])
        optimizer.step()
        scheduler.step()
        losses.append(float(loss.detach()))
        if time_budget is not None and step == PROBE_STEPS:
            fitted = int(time_budget * step / (time.perf_counter() - start))
            total = max(step, min(cfg["steps"], fitted))
            scheduler.T_max = total
            print(f"{total} steps fit the {time_budget:.0f} s budget", flush=True)
        if step % log_every == 0 or step == total:
            rate = step / (time.perf_counter() - start)
            recent = float(np.mean(losses[-log_every:]))
            print(f"step {step:6d}  loss {recent:.4f}  {rate:.1f} steps/s", flush=True)
        if max_seconds is not None and time.perf_counter() - start > max_seconds:
            print(f"stopping early at step {step} (--max-seconds {max_seconds})", flush=True)
            break
    wall = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    if shard:
        _write_shards(policy, out)
    summary = {
        "steps": step,
        "planned_steps": cfg["steps"],
        "time_budget_s": time_budget,
        "shift": shift,
        "batch_size": batch_size,
        "seed": seed,
        "device": device,
        "gpu": torch.cuda.get_device_name() if device.startswith("cuda") else None,
        "torch": torch.__version__,
        "deterministic": deterministic,
        "wall_time_s": round(wall, 1),
        "final_loss": float(np.mean(losses[-log_every:])),
        "parameters": params,
        "frames": int(n),
        "episodes": len(np.unique(episodes)),
        "settings": cfg,
        "continued_from": previous,
    }
    (out / "train_summary.json").write_text(json.dumps(summary, indent=1))
    return summary


#: Steps timed before ``time_budget`` fixes the length of a run.
PROBE_STEPS = 200


def random_shift(frames: Any, pad: int, rng: np.random.Generator) -> Any:
    """Each image of ``frames`` (B, C, H, W) padded by ``pad`` pixels (edges replicated) and
    cropped back to H x W at an offset drawn from ``rng`` (the random-shift augmentation of
    image-based imitation and RL).

    Parameters
    ----------
    frames
        Float image batch (a torch tensor).
    pad
        Largest shift in pixels.
    rng
        Source of the offsets (seeded with the run).
    """
    import torch

    batch, _, height, width = frames.shape
    padded = torch.nn.functional.pad(frames, (pad, pad, pad, pad), mode="replicate")
    offsets = torch.as_tensor(rng.integers(0, 2 * pad + 1, (batch, 2)), device=frames.device)
    rows = offsets[:, 0, None] + torch.arange(height, device=frames.device)[None, :]
    cols = offsets[:, 1, None] + torch.arange(width, device=frames.device)[None, :]
    picked = padded[
        torch.arange(batch, device=frames.device)[:, None, None],
        :,
        rows[:, :, None],
        cols[:, None, :],
    ]  # (B, H, W, C): the advanced indices come first
    return picked.permute(0, 3, 1, 2)


def _raw_weights(raw: Path) -> dict[str, Any]:
    """fp32 weights of a raw training output: ``model.safetensors`` or its fp16 shards."""
    from safetensors.torch import load_file

    shards = sorted(raw.glob("shard-*.safetensors"))
    files = shards or [raw / "model.safetensors"]
    state: dict[str, Any] = {}
    for file in files:
        state.update(load_file(str(file)))
    return {name: tensor.float() for name, tensor in state.items()}


def _write_shards(policy: Any, out: Path, limit_bytes: int = 12_000_000) -> None:
    from safetensors.torch import save_file

    shards: list[dict[str, Any]] = [{}]
    size = 0
    for name, tensor in policy.state_dict().items():
        t = tensor.detach().to("cpu").half().contiguous()
        nbytes = t.numel() * 2
        if size + nbytes > limit_bytes and shards[-1]:
            shards.append({})
            size = 0
        shards[-1][name] = t
        size += nbytes
    for i, shard in enumerate(shards):
        save_file(shard, str(out / f"shard-{i:02d}.safetensors"))
    (out / "model.safetensors").unlink()


# ---------------------------------------------------------------------------------- package
def package(raw: Path, npz: Path, out: Path) -> Path:
    """Turn a raw training output into the shipped checkpoint: fp16 weights plus processors.

    Parameters
    ----------
    raw
        A ``save_pretrained`` folder written by :func:`train` (or fp16 shards of one).
    npz
        The training arrays (for the dataset stats the processors normalise with).
    out
        The checkpoint folder to write (``examples/checkpoints/<name>``).
    """
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.act.processor_act import make_act_pre_post_processors

    # Either form of raw output: fp32 ``model.safetensors`` or the fp16 shards that come back
    # from the GPU machine (its file-size limit).
    config = PreTrainedConfig.from_pretrained(raw)
    config.device = "cpu"
    policy = ACTPolicy(config)
    policy.load_state_dict(_raw_weights(raw), strict=True)
    policy.config.device = "cpu"
    policy.to("cpu")
    policy.half()
    data = np.load(npz)
    preprocessor, postprocessor = make_act_pre_post_processors(
        policy.config, dataset_stats=_stats_from(data)
    )
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    preprocessor.save_pretrained(out)
    postprocessor.save_pretrained(out)
    summary = raw / "train_summary.json"
    if summary.is_file():
        (out / "train_summary.json").write_text(summary.read_text())
    return out


# ---------------------------------------------------------------------------------- evaluate
def evaluate(checkpoint: Path, episodes: int = 50, seed: int = 12345) -> dict[str, Any]:
    """Success rate with the distractor where the demos had it (held-out draws) and removed.

    Parameters
    ----------
    checkpoint
        The packaged checkpoint folder.
    episodes
        Rollouts per condition.
    seed
        Seed of the held-out placement stream (the demos used ``--seed``, default 0).
    """
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from collect_demos import IMAGE_SIZE, demo_placements

    from pytest_pbs.policies.lerobot_policy import load_policy
    from pytest_pbs.run.rollout import run_rollout
    from pytest_pbs.sim import load_scene

    scene = load_scene("tabletop", image_size=IMAGE_SIZE)
    policy = load_policy(checkpoint, scene=scene, num_threads=1)
    draws = demo_placements(scene, seed)  # type: ignore[arg-type]
    far = [run_rollout(scene, policy, next(draws)[:2], seed=seed + i) for i in range(episodes)]
    removed = [run_rollout(scene, policy, None, seed=seed + i) for i in range(episodes)]
    scene.close()
    return {
        "success_distractor_out_of_the_way": sum(r.success for r in far) / episodes,
        "success_distractor_removed": sum(r.success for r in removed) / episodes,
        "errors": sum(r.error is not None for r in far + removed),
        "episodes_per_condition": episodes,
    }


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    stages = ["collect", "export", "train", "package", "evaluate", "all"]
    parser.add_argument("stage", choices=stages)
    parser.add_argument("--work", type=Path, default=Path(".pbs/train"))
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--steps", type=int, default=DEFAULTS["steps"])
    parser.add_argument("--batch-size", type=int, default=DEFAULTS["batch_size"])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--shard", action="store_true", help="fp16 shards (GPU machine)")
    parser.add_argument(
        "--train-seed", type=int, default=None, help="seed of training alone (default --seed)"
    )
    parser.add_argument(
        "--deterministic", action="store_true", help="deterministic CUDA kernels (same GPU)"
    )
    parser.add_argument("--max-seconds", type=float, default=None)
    parser.add_argument("--raw", type=Path, default=None, help="raw training output folder")
    parser.add_argument("--npz", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=Path("examples/checkpoints/act_tabletop"))
    args = parser.parse_args(argv)
    root = args.work / "demos"
    npz = args.npz or args.work / "demos.npz"
    raw = args.raw or args.work / "raw"
    if args.stage in ("collect", "all"):
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from collect_demos import collect

        s = collect(root, args.episodes, seed=args.seed)
        print(f"collected {s.episodes_kept} episodes, {s.frames} frames in {s.wall_time:.0f} s")
    if args.stage in ("export", "all"):
        print(export_arrays(root, npz))
    if args.stage in ("train", "all"):
        settings = {"steps": args.steps, "batch_size": args.batch_size}
        summary = train(
            npz,
            raw,
            args.device,
            args.seed if args.train_seed is None else args.train_seed,
            settings,
            threads=args.threads,
            shard=args.shard,
            max_seconds=args.max_seconds,
            deterministic=args.deterministic,
        )
        print(summary)
    if args.stage in ("package", "all"):
        print(package(raw, npz, args.out))
    if args.stage in ("evaluate", "all"):
        print(evaluate(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
