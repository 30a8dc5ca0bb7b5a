"""LoRA fine-tuning of a LeRobot policy with peft, on its own loss and its own processors.

The adapter is saved the way LeRobot itself does it (``PreTrainedPolicy.wrap_with_peft``, then
``PeftModel.save_pretrained`` plus the policy config with ``use_peft = true``): the output folder
holds ``adapter_config.json`` (whose ``base_model_name_or_path`` names the base checkpoint),
``adapter_model.safetensors``, ``config.json`` and the pre/post-processors, so
:func:`pytest_pbs.policies.lerobot_policy.load_policy` (and lerobot's own ``make_policy``) load
base + adapter offline.
"""

from __future__ import annotations

import importlib.util
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.mitigation.data import ChunkSampler, FrameArrays, read_frames

# Loading lives with the policy adapter (policies never import mitigation); re-exported here.
from pytest_pbs.policies.lerobot_policy import adapter_base_path as adapter_base_path
from pytest_pbs.policies.lerobot_policy import (
    load_adapter_for_inference as load_adapter_for_inference,
)
from pytest_pbs.policies.lerobot_policy import load_checkpoint

#: LoRA targets of ACT: the transformer's feed-forward and attention output projections.
DEFAULT_TARGET_MODULES = ("linear1", "linear2", "out_proj")


@dataclass(frozen=True)
class FinetuneSettings:
    """Options of :func:`finetune`.

    Attributes
    ----------
    rank, alpha : int
        LoRA rank ``r`` and scaling ``lora_alpha``.
    target_modules : tuple of str
        Module names (suffixes) that get adapters.
    steps : int
        Optimisation steps.
    lr : float
        AdamW learning rate.
    batch_size : int
        Frames per batch.
    mix : float
        Share of each batch drawn from the original training data (0 = demos only), to keep the
        rest of the workspace as it was.
    seed : int
        Seeds torch and the batch sampler.
    device : str
        ``"cpu"`` or ``"cuda"``.
    dropout : float
        LoRA dropout.
    """

    rank: int = 8
    alpha: int = 16
    target_modules: tuple[str, ...] = DEFAULT_TARGET_MODULES
    steps: int = 1500
    lr: float = 1e-3
    batch_size: int = 32
    mix: float = 0.3
    seed: int = 0
    device: str = "cpu"
    dropout: float = 0.0


@dataclass(frozen=True)
class FinetuneSummary:
    """What :func:`finetune` did.

    Attributes
    ----------
    out : str
        The adapter folder.
    base : str
        The base checkpoint.
    trainable_parameters, total_parameters : int
        Parameters trained (the adapter) and in the whole model.
    demo_frames, original_frames : int
        Frames of the demonstrations and of the mixed-in original data.
    first_loss, final_loss : float
        Mean loss of the first and last 50 steps.
    wall_time : float
        Seconds of training.
    settings : dict
        The :class:`FinetuneSettings` used.
    """

    out: str
    base: str
    trainable_parameters: int
    total_parameters: int
    demo_frames: int
    original_frames: int
    first_loss: float
    final_loss: float
    wall_time: float
    settings: dict[str, object] = field(default_factory=dict)


def _require() -> None:
    for module, extra in (("torch", "lerobot"), ("lerobot", "lerobot"), ("peft", "lerobot")):
        if importlib.util.find_spec(module) is None:
            raise PbsMissingExtraError(module, extra=extra)


def load_base_for_training(
    path: str | os.PathLike[str], device: str = "cpu"
) -> tuple[Any, Any, Any]:
    """A LeRobot checkpoint's policy (float32, train mode) and its pre/post-processors."""
    _require()
    directory = Path(path)
    if not (directory / "config.json").is_file():
        raise PbsInputError(f"--policy {directory}: not a LeRobot checkpoint (no config.json)")
    policy, preprocessor, postprocessor = load_checkpoint(directory, device)
    policy.train()
    return policy, preprocessor, postprocessor


def finetune(
    policy_path: str | os.PathLike[str],
    datasets: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    settings: FinetuneSettings | None = None,
    original: Sequence[str | os.PathLike[str]] = (),
    log: Callable[[str], object] = print,
) -> FinetuneSummary:
    """LoRA-fine-tune a LeRobot policy on demonstration datasets.

    Parameters
    ----------
    policy_path
        Base checkpoint (a ``save_pretrained`` folder).
    datasets
        LeRobotDataset folders of the new demonstrations.
    out
        Adapter folder to write (created; must not hold another adapter).
    settings
        Rank, alpha, target modules, steps, learning rate, mix share...
    original
        LeRobotDataset folders of the original training data, mixed in at ``settings.mix``.
    log
        Called with one progress line at a time.
    """
    settings = settings or FinetuneSettings()
    base = Path(policy_path).resolve()
    out_dir = Path(out)
    _check_request(settings, datasets, original, out_dir)
    policy, preprocessor, postprocessor = load_base_for_training(base, settings.device)

    import torch

    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    frames, weights, n_demo, n_original = _training_frames(datasets, original, settings.mix)
    _check_cameras(policy, frames)
    sampler = ChunkSampler(frames, int(getattr(policy.config, "chunk_size", 1)), weights)
    policy.config.pretrained_path = base
    peft_model = _wrap_with_lora(policy, settings)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    n_trainable = sum(p.numel() for p in trainable)
    n_total = sum(p.numel() for p in policy.parameters())
    log(
        f"finetune: LoRA r={settings.rank} alpha={settings.alpha} on "
        f"{list(settings.target_modules)}: {n_trainable} trainable of {n_total} parameters; "
        f"{n_demo} demo frames + {n_original} original frames (mix {settings.mix})"
    )
    start = time.perf_counter()
    losses = _train(policy, preprocessor, sampler, trainable, settings, rng, log)
    wall = time.perf_counter() - start

    _save_adapter(out_dir, peft_model, policy, preprocessor, postprocessor)
    summary = FinetuneSummary(
        out=str(out_dir),
        base=str(base),
        trainable_parameters=int(n_trainable),
        total_parameters=int(n_total),
        demo_frames=n_demo,
        original_frames=n_original,
        first_loss=float(np.mean(losses[:50])),
        final_loss=float(np.mean(losses[-50:])),
        wall_time=round(wall, 2),
        settings={**asdict(settings), "target_modules": list(settings.target_modules)},
    )
    (out_dir / "finetune_summary.json").write_text(json.dumps(asdict(summary), indent=1) + "\n")
    return summary


def _check_request(
    settings: FinetuneSettings,
    datasets: Sequence[str | os.PathLike[str]],
    original: Sequence[str | os.PathLike[str]],
    out_dir: Path,
) -> None:
    """Refuse a fine-tune that cannot run as asked, before the checkpoint is loaded."""
    if not datasets:
        raise PbsInputError("finetune needs at least one --dataset")
    if not 0.0 <= settings.mix < 1.0:
        raise PbsInputError(f"invalid --mix {settings.mix}: must lie in [0, 1)")
    if settings.mix > 0 and not original:
        raise PbsInputError(f"--mix {settings.mix} needs --original DATASET (the training data)")
    if (out_dir / "adapter_config.json").exists():
        raise PbsInputError(f"{out_dir} already holds an adapter; choose a new --out")


def _save_adapter(
    out_dir: Path, peft_model: Any, policy: Any, preprocessor: Any, postprocessor: Any
) -> None:
    """The adapter, the policy's config (``use_peft``) and its processors, as lerobot loads
    them."""
    out_dir.mkdir(parents=True, exist_ok=True)
    peft_model.save_pretrained(str(out_dir))
    policy.config.use_peft = True
    policy.config.save_pretrained(out_dir)
    preprocessor.save_pretrained(out_dir)
    postprocessor.save_pretrained(out_dir)


def _training_frames(
    datasets: Sequence[str | os.PathLike[str]],
    original: Sequence[str | os.PathLike[str]],
    mix: float,
) -> tuple[FrameArrays, np.ndarray, int, int]:
    """The demonstrations' frames and, at share ``mix``, the original data's; the sampling
    weight of every frame and both counts."""
    demos = FrameArrays.concatenate([read_frames(d) for d in datasets])
    parts = [demos]
    weights = np.full(demos.n, (1.0 - mix) / demos.n)
    n_original = 0
    if mix > 0:
        old = FrameArrays.concatenate([read_frames(d) for d in original])
        n_original = old.n
        parts.append(old)
        weights = np.concatenate([weights, np.full(old.n, mix / old.n)])
    return FrameArrays.concatenate(parts), weights, demos.n, n_original


def _check_cameras(policy: Any, frames: FrameArrays) -> None:
    """Refuse datasets whose cameras or image sizes are not what the policy reads."""
    expected = {k for k in policy.config.input_features if k.startswith("observation.images.")}
    if expected != set(frames.images):
        raise PbsInputError(
            f"the policy reads cameras {sorted(expected)} but the datasets hold "
            f"{sorted(frames.images)}"
        )
    for key in sorted(expected):
        want = tuple(int(v) for v in policy.config.input_features[key].shape)  # (C, H, W)
        have = (3, *frames.images[key].shape[1:3])
        if want != have:
            raise PbsInputError(
                f"the policy reads {key} of shape {want} but the datasets hold {have}: record "
                "the demonstrations with the policy's image size"
            )


def _wrap_with_lora(policy: Any, settings: FinetuneSettings) -> Any:
    """LeRobot's own ``wrap_with_peft`` with the settings' LoRA; the peft model."""
    from peft import LoraConfig

    lora = LoraConfig(
        r=settings.rank,
        lora_alpha=settings.alpha,
        target_modules=list(settings.target_modules),
        lora_dropout=settings.dropout,
    )
    try:
        return policy.wrap_with_peft(peft_config=lora)
    except ValueError as exc:
        raise PbsInputError(
            f"cannot put LoRA on {policy.config.type} with target modules "
            f"{list(settings.target_modules)}: {exc}"
        ) from None


def _train(
    policy: Any,
    preprocessor: Any,
    sampler: ChunkSampler,
    trainable: list[torch.nn.Parameter],
    settings: FinetuneSettings,
    rng: np.random.Generator,
    log: Callable[[str], object],
) -> list[float]:
    """AdamW on the policy's own training loss; the loss of every step."""
    import torch

    optimizer = torch.optim.AdamW(trainable, lr=settings.lr)
    policy.train()
    losses: list[float] = []
    start = time.perf_counter()
    for step in range(1, settings.steps + 1):
        batch = preprocessor(sampler.batch(settings.batch_size, rng, settings.device))
        loss, _ = policy.forward(batch)  # the policy's own training loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trainable, 10.0)
        optimizer.step()
        losses.append(float(loss.detach()))
        if step % 100 == 0 or step == settings.steps:
            rate = step / (time.perf_counter() - start)
            log(
                f"finetune: step {step}/{settings.steps} loss {np.mean(losses[-100:]):.4f} "
                f"({rate:.1f} steps/s)"
            )
    return losses


def save_merged(adapter: str | os.PathLike[str], out: str | os.PathLike[str]) -> Path:
    """Save base + adapter merged as a plain checkpoint (the base of a next mitigation round)."""
    policy, preprocessor, postprocessor = load_adapter_for_inference(adapter)
    policy.config.use_peft = False
    policy.config.pretrained_path = None
    target = Path(out)
    target.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(target)
    preprocessor.save_pretrained(target)
    postprocessor.save_pretrained(target)
    return target
