"""How a LeRobot policy's forward pass draws its randomness: per slot, from the rollout's seed.

A policy that samples (a diffusion policy's denoising, a flow-matching VLA's initial noise)
must give a slot the same actions whichever slots share its forward pass, and the same actions
as an unbatched loop: otherwise outcomes change with ``-n``, ``--pbs-batch`` and the order the
slots run in, and paired comparisons of two runs pair different rollouts. So every chunk a
slot asks for draws from a ``torch.Generator`` of its own, seeded from the rollout's seed and
the chunk's index (:func:`chunk_generator`), never from torch's global generator.

One sampler per policy family (:func:`sampler_for`):

- :class:`DirectChunks` (ACT): inference draws nothing; ``predict_action_chunk`` on the batch.
- :class:`DiffusionChunks` (``diffusion``): lerobot 0.4's ``DiffusionModel.conditional_sample``
  draws the initial noise (``torch.randn``) and, for DDPM, each denoising step's noise
  (``scheduler.step(..., generator=...)``), but ``generate_actions`` passes it no generator.
  The initial noise is drawn here, per slot, and given as ``noise=``; the per-slot generators
  reach the scheduler steps through ``conditional_sample``'s own ``generator`` argument (a list
  of generators, one per batch row, which diffusers' ``randn_tensor`` draws row by row). The
  observation history (``n_obs_steps``) is kept per slot, as ``DiffusionPolicy.select_action``
  keeps it, so slots batch at any history length.
- :class:`SeededPerSlot` (any other type): it may draw from torch's global generator anywhere,
  so each slot's forward pass runs alone, under a forked global generator seeded from the
  slot's generator.
"""

from __future__ import annotations

import contextlib
from collections import deque
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    import torch

__all__ = [
    "ChunkSampler",
    "DiffusionChunks",
    "DirectChunks",
    "Frame",
    "SeededPerSlot",
    "chunk_generator",
    "sampler_for",
]

#: One slot's preprocessed observation, as its history keeps it (batch dimension 1).
Frame = dict[str, Any]

#: Policy types whose inference draws no random numbers (checked in their lerobot 0.4 code:
#: ACT's VAE encoder samples its latent in training only).
DETERMINISTIC_TYPES = frozenset({"act"})


def chunk_generator(seed: int, chunk: int) -> torch.Generator:
    """A CPU ``torch.Generator`` for chunk number ``chunk`` of the episode seeded ``seed``.

    Derived through numpy's ``SeedSequence``, so neighbouring seeds and chunks give unrelated
    streams; CPU, so the draws are the same on every device.
    """
    import torch

    state = np.random.SeedSequence([int(seed) % 2**64, int(chunk)]).generate_state(2, np.uint32)
    generator = torch.Generator(device="cpu")
    generator.manual_seed((int(state[0]) << 32) | int(state[1]))
    return generator


class ChunkSampler(Protocol):
    """How one policy family turns slots' histories into action chunks.

    Attributes
    ----------
    history : int
        Observations a forward pass reads per slot (1: the current one only; more: every
        step's observation is kept).
    """

    history: int

    def frames(self, prepared: dict[str, Any], count: int) -> list[Frame]:
        """Split a preprocessed batch of ``count`` observations into per-slot frames."""
        ...

    def predict(
        self, histories: Sequence[deque[Frame]], generators: Sequence[torch.Generator]
    ) -> torch.Tensor:
        """The normalised chunks ``(B, n_action_steps, action_dim)`` of ``B`` slots."""
        ...


def _rows(prepared: dict[str, Any], count: int) -> list[Frame]:
    """``prepared`` split into ``count`` single-row batches (tensors sliced, lists indexed)."""
    rows: list[Frame] = [{} for _ in range(count)]
    for key, value in prepared.items():
        for i, row in enumerate(rows):
            if hasattr(value, "shape") and getattr(value, "ndim", 0) > 0:
                row[key] = value[i : i + 1]
            elif isinstance(value, list) and len(value) == count:
                row[key] = [value[i]]
            else:
                row[key] = value
    return rows


def _collate(frames: Sequence[Frame]) -> dict[str, Any]:
    """Single-row frames back into one batch."""
    import torch

    batch: dict[str, Any] = {}
    for key, first in frames[0].items():
        if hasattr(first, "shape"):
            batch[key] = torch.cat([frame[key] for frame in frames])
        elif isinstance(first, list):
            batch[key] = [item for frame in frames for item in frame[key]]
        else:
            batch[key] = first
    return batch


class DirectChunks:
    """A policy whose inference draws nothing: one ``predict_action_chunk`` for all slots."""

    history = 1

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def frames(self, prepared: dict[str, Any], count: int) -> list[Frame]:
        return _rows(prepared, count)

    def predict(
        self, histories: Sequence[deque[Frame]], generators: Sequence[torch.Generator]
    ) -> torch.Tensor:
        return self.policy.predict_action_chunk(_collate([h[-1] for h in histories]))


class SeededPerSlot:
    """A policy that may draw from torch's global generator: each slot's forward pass alone,
    under a forked global generator seeded from the slot's own."""

    history = 1

    def __init__(self, policy: Any, device: str) -> None:
        self.policy = policy
        self._devices = [] if not str(device).startswith("cuda") else [_cuda_index(device)]

    def frames(self, prepared: dict[str, Any], count: int) -> list[Frame]:
        return _rows(prepared, count)

    def predict(
        self, histories: Sequence[deque[Frame]], generators: Sequence[torch.Generator]
    ) -> torch.Tensor:
        import torch

        chunks = []
        for history, generator in zip(histories, generators, strict=True):
            seed = int(torch.randint(0, 2**62, (1,), generator=generator))
            with torch.random.fork_rng(devices=self._devices):
                torch.manual_seed(seed)
                chunks.append(self.policy.predict_action_chunk(history[-1]))
        return torch.cat(chunks)


class DiffusionChunks:
    """lerobot's ``DiffusionPolicy`` with per-slot noise and per-slot observation history."""

    def __init__(self, policy: Any) -> None:
        config = policy.config
        self.policy = policy
        self.history = int(config.n_obs_steps)
        self._images = list(config.image_features)
        self._env_state = config.env_state_feature is not None
        self._shape = (int(config.horizon), int(config.action_feature.shape[0]))

    def frames(self, prepared: dict[str, Any], count: int) -> list[Frame]:
        import torch
        from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

        frame: dict[str, Any] = {OBS_STATE: prepared[OBS_STATE]}
        if self._images:  # as DiffusionPolicy.select_action stacks them
            frame[OBS_IMAGES] = torch.stack([prepared[key] for key in self._images], dim=-4)
        if self._env_state:
            frame[OBS_ENV_STATE] = prepared[OBS_ENV_STATE]
        return _rows(frame, count)

    def predict(
        self, histories: Sequence[deque[Frame]], generators: Sequence[torch.Generator]
    ) -> torch.Tensor:
        import torch

        batch = _collate(
            [{k: torch.stack([f[k] for f in h], dim=1) for k in h[0]} for h in histories]
        )
        model = self.policy.diffusion
        parameter = next(model.parameters())
        noise = torch.cat([torch.randn((1, *self._shape), generator=g) for g in generators])
        noise = noise.to(device=parameter.device, dtype=parameter.dtype)
        with _sampling_generators(model, list(generators)):
            return model.generate_actions(batch, noise=noise)


@contextlib.contextmanager
def _sampling_generators(model: Any, generators: list[torch.Generator]) -> Iterator[None]:
    """``model.conditional_sample`` called with ``generator=generators`` while open (lerobot's
    ``generate_actions`` calls it without one)."""
    original = model.conditional_sample

    def conditional_sample(
        batch_size: int,
        global_cond: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return original(batch_size, global_cond=global_cond, generator=generators, noise=noise)

    model.conditional_sample = conditional_sample  # an instance attribute shadows the method
    try:
        yield
    finally:
        del model.conditional_sample


def _cuda_index(device: str) -> int:
    import torch

    index = torch.device(device).index
    return int(index) if index is not None else int(torch.cuda.current_device())


def sampler_for(policy: Any, device: str) -> ChunkSampler | None:
    """The sampler of ``policy``; None where slots cannot share forward passes (temporal
    ensembling, or another type's observation history, kept inside the policy)."""
    config = policy.config
    kind = str(getattr(config, "type", ""))
    if getattr(config, "temporal_ensemble_coeff", None) is not None:
        return None
    if not hasattr(policy, "predict_action_chunk"):
        return None
    if kind == "diffusion" and hasattr(policy, "diffusion"):
        return DiffusionChunks(policy)
    history = getattr(config, "n_obs_steps", 1)
    if history is not None and int(history) > 1:
        return None
    if kind in DETERMINISTIC_TYPES:
        return DirectChunks(policy)
    return SeededPerSlot(policy, device)
