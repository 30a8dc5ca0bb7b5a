"""Training frames read from a LeRobotDataset, and action-chunk batches for the policy's loss."""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError

STATE_KEY = "observation.state"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."


@dataclass(frozen=True)
class FrameArrays:
    """Every frame of a dataset as plain arrays.

    Attributes
    ----------
    images : dict of str to numpy.ndarray
        ``uint8`` ``(N, H, W, 3)`` per camera key (``observation.images.<camera>``).
    states, actions : numpy.ndarray
        ``float32`` ``(N, D)``.
    episodes : numpy.ndarray
        Episode index of each frame (unique across merged datasets).
    """

    images: dict[str, np.ndarray]
    states: np.ndarray
    actions: np.ndarray
    episodes: np.ndarray

    @property
    def n(self) -> int:
        """Number of frames."""
        return int(self.states.shape[0])

    @classmethod
    def concatenate(cls, parts: list[FrameArrays]) -> FrameArrays:
        """Frames of several datasets, episodes renumbered so they stay distinct."""
        offset = 0
        episodes = []
        for part in parts:
            episodes.append(part.episodes + offset)
            offset += int(part.episodes.max()) + 1 if part.n else 0
        keys = parts[0].images.keys()
        return cls(
            images={k: np.concatenate([p.images[k] for p in parts]) for k in keys},
            states=np.concatenate([p.states for p in parts]),
            actions=np.concatenate([p.actions for p in parts]),
            episodes=np.concatenate(episodes),
        )


def read_frames(root: str | os.PathLike[str], repo_id: str = "pytest-pbs/demos") -> FrameArrays:
    """Read a local LeRobotDataset (lerobot's own API) into :class:`FrameArrays`.

    Raises
    ------
    PbsInputError
        If ``root`` is not a LeRobotDataset folder.
    """
    for module in ("torch", "lerobot"):
        if importlib.util.find_spec(module) is None:
            raise PbsMissingExtraError(module, extra="lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    path = Path(root)
    if not (path / "meta" / "info.json").is_file():
        raise PbsInputError(f"{path} is not a LeRobotDataset folder (no meta/info.json)")
    dataset = LeRobotDataset(repo_id, root=path)
    hf = dataset.hf_dataset.with_format(None)
    n = len(hf)
    if n == 0:
        raise PbsInputError(f"dataset {path} holds no frames")
    camera_keys = [k for k in dataset.meta.camera_keys]
    images: dict[str, np.ndarray] = {}
    for key in camera_keys:
        first = np.asarray(dataset[0][key])
        _, height, width = first.shape
        images[key] = np.empty((n, height, width, 3), dtype=np.uint8)
    for i in range(n):
        item: Any = dataset[i]
        for key in camera_keys:
            # dataset[i] decodes the stored image to float CHW in [0, 1]
            chw = np.asarray(item[key])
            images[key][i] = np.round(np.transpose(chw, (1, 2, 0)) * 255.0).astype(np.uint8)
    return FrameArrays(
        images=images,
        states=np.stack([np.asarray(s, dtype=np.float32) for s in hf[STATE_KEY]]),
        actions=np.stack([np.asarray(a, dtype=np.float32) for a in hf[ACTION_KEY]]),
        episodes=np.asarray(hf["episode_index"], dtype=np.int64),
    )


class ChunkSampler:
    """Random batches of (observation, action chunk) pairs, as LeRobot's ACT/Diffusion expect.

    The chunk of frame ``t`` is the actions ``t .. t + chunk - 1`` of the same episode; steps past
    the episode's end repeat its last action and are flagged in ``action_is_pad``.

    Parameters
    ----------
    frames
        The training frames.
    chunk
        Action chunk length (the policy's ``chunk_size``).
    weights
        Optional per-frame sampling weights (e.g. to mix two datasets in a chosen share).
    """

    def __init__(self, frames: FrameArrays, chunk: int, weights: np.ndarray | None = None) -> None:
        self.frames = frames
        n = frames.n
        ends = np.zeros(n, dtype=np.int64)
        for episode in np.unique(frames.episodes):
            index = np.flatnonzero(frames.episodes == episode)
            ends[index] = index[-1]
        raw = np.arange(n)[:, None] + np.arange(chunk)[None, :]
        self.chunk_index = np.minimum(raw, ends[:, None])
        self.chunk_pad = raw > ends[:, None]
        self.probabilities = None if weights is None else weights / weights.sum()

    def batch(
        self, size: int, rng: np.random.Generator, device: str = "cpu"
    ) -> dict[str, torch.Tensor]:
        """One batch of ``size`` frames as torch tensors (images float CHW in [0, 1])."""
        import torch

        index = rng.choice(self.frames.n, size=size, p=self.probabilities)
        batch: dict[str, torch.Tensor] = {
            key: torch.as_tensor(images[index]).permute(0, 3, 1, 2).float().div(255.0).to(device)
            for key, images in self.frames.images.items()
        }
        batch[STATE_KEY] = torch.as_tensor(self.frames.states[index]).to(device)
        batch[ACTION_KEY] = torch.as_tensor(self.frames.actions[self.chunk_index[index]]).to(device)
        batch["action_is_pad"] = torch.as_tensor(self.chunk_pad[index]).to(device)
        return batch
