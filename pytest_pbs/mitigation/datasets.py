"""Record rollouts (scripted-expert demonstrations, usually) as a LeRobotDataset.

Only lerobot's own dataset API is used (``LeRobotDataset.create``, ``add_frame``,
``save_episode``, ``finalize``), so the result loads with ``LeRobotDataset(repo_id, root=...)``
and trains any LeRobot policy. Everything is local (``root=``); nothing touches the hub.
Images are stored as PNG frames (``use_videos=False``), which needs no video codec.

lerobot and torch are imported lazily; without them :class:`PbsMissingExtraError` names the
pip extra (``lerobot``).
"""

from __future__ import annotations

import importlib.util
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pytest_pbs.core.seeding import Position
from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.policies.base import Observation, Policy
from pytest_pbs.sim.base import STATE_KEY, TASK_KEY, Scene, image_key

__all__ = ["RecordSummary", "dataset_features", "record_episodes"]

#: Key of the action column in a LeRobotDataset.
ACTION_KEY = "action"

Placement = Position | tuple[float, float] | None


@dataclass(frozen=True)
class RecordSummary:
    """What :func:`record_episodes` wrote.

    Attributes
    ----------
    root : Path
        Dataset folder (load it with ``LeRobotDataset(repo_id, root=root)``).
    repo_id : str
        The dataset's repo id (a local name; nothing is pushed).
    episodes_kept : int
        Successful episodes written.
    episodes_failed : int
        Episodes run to the end whose task did not succeed (not written).
    episodes_rejected : int
        Episodes whose placement or simulation ended in an error (not written).
    frames : int
        Frames written in total.
    wall_time : float
        Seconds spent recording (simulation, policy and writing).
    placements : list of tuple
        ``(x, y, seed)`` of every kept episode, in dataset order (``x, y`` are ``None`` when
        the distractor was removed).
    """

    root: Path
    repo_id: str
    episodes_kept: int
    episodes_failed: int
    episodes_rejected: int
    frames: int
    wall_time: float
    placements: list[tuple[float | None, float | None, int]] = field(default_factory=list)


def _require_lerobot() -> None:
    for module in ("torch", "lerobot"):
        if importlib.util.find_spec(module) is None:
            raise PbsMissingExtraError(module, extra="lerobot")


def dataset_features(scene: Scene, observation: Observation) -> dict[str, dict[str, object]]:
    """LeRobotDataset ``features`` for ``scene``'s observations and actions.

    Parameters
    ----------
    scene
        The scene (its cameras and ``action_dim``).
    observation
        One observation of the scene, to read the image and state shapes from.

    Returns
    -------
    dict
        ``{"observation.images.<camera>": image, "observation.state": float32,
        "action": float32}`` in lerobot's feature format.
    """
    features: dict[str, dict[str, object]] = {}
    for camera in scene.camera_names:
        key = image_key(camera)
        shape = tuple(int(s) for s in np.asarray(observation[key]).shape)
        features[key] = {
            "dtype": "image",
            "shape": shape,
            "names": ["height", "width", "channels"],
        }
    state = np.asarray(observation[STATE_KEY], dtype=np.float32).reshape(-1)
    features[STATE_KEY] = {
        "dtype": "float32",
        "shape": (int(state.shape[0]),),
        "names": [f"state_{i}" for i in range(state.shape[0])],
    }
    features[ACTION_KEY] = {
        "dtype": "float32",
        "shape": (int(scene.action_dim),),
        "names": [f"action_{i}" for i in range(scene.action_dim)],
    }
    return features


def _resolve_placement(item: Placement, index: int) -> tuple[tuple[float, float] | None, int]:
    if isinstance(item, Position):
        return (float(item.x), float(item.y)), int(item.seed)
    if item is None:
        return None, index
    try:
        if len(item) == 3:
            x, y, seed = item
            if x is None:
                return None, int(seed)
            return (float(x), float(y)), int(seed)
        x, y = item
    except (TypeError, ValueError):
        raise PbsInputError(
            f"placement {index} must be a Position, an (x, y) pair, an (x, y, seed) triple or "
            f"None, got {item!r}"
        ) from None
    return (float(x), float(y)), index


def record_episodes(
    scene: Scene,
    placements: Iterable[Placement | tuple[float | None, float | None, int]],
    root: str | os.PathLike[str],
    repo_id: str = "pytest-pbs/demos",
    policy: Policy | Callable[[], Policy] | None = None,
    horizon: int | None = None,
    max_episodes: int | None = None,
    fps: int | None = None,
    progress: Callable[[int, int, int], None] | None = None,
    resume: bool = False,
) -> RecordSummary:
    """Run ``policy`` in ``scene`` from each placement; write the successful episodes.

    Parameters
    ----------
    scene
        The scene to record in (its cameras become image features).
    placements
        Distractor placements: :class:`~pytest_pbs.core.seeding.Position` objects (their seed
        is used), ``(x, y, seed)`` triples, ``(x, y)`` pairs (seed = the item's index) or
        ``None`` (distractor removed).
    root
        Dataset folder; must not exist yet (lerobot refuses to overwrite).
    repo_id
        Local name of the dataset.
    policy
        The demonstrator: a policy, or a zero-argument factory called once; default
        ``scene.expert()`` (the scripted expert).
    horizon
        Maximum control steps per episode; default ``scene.horizon``.
    max_episodes
        Stop after this many successful episodes (default: use every placement).
    fps
        Dataset frame rate; default the scene's control rate.
    progress
        Called as ``progress(kept, failed, rejected)`` after every episode.
    resume
        Append to the dataset at ``root`` if it exists (as ``lerobot-record --resume`` does)
        instead of refusing it.

    Returns
    -------
    RecordSummary
        Counts, the dataset root and the kept placements.

    Raises
    ------
    PbsMissingExtraError
        If lerobot or torch is not installed (extra ``lerobot``).
    PbsInputError
        If ``root`` exists already or a placement is malformed.
    """
    _require_lerobot()
    from pytest_pbs.sim.base import PlacementRejected, SimulationError

    recorder = _Recorder(scene, Path(root), repo_id, fps, resume)
    demonstrator = _demonstrator(scene, policy)
    limit = int(scene.horizon if horizon is None else horizon)
    start = time.perf_counter()
    try:
        for index, item in enumerate(placements):
            if max_episodes is not None and recorder.kept >= max_episodes:
                break
            xy, seed = _resolve_placement(item, index)  # type: ignore[arg-type]
            try:
                episode = _play_episode(scene, demonstrator, xy, seed, limit)
            except (PlacementRejected, SimulationError, FloatingPointError):
                recorder.rejected += 1
            else:
                recorder.add(episode, xy, seed)
            if progress is not None:
                progress(recorder.kept, recorder.failed, recorder.rejected)
    finally:
        recorder.finalize()
    return recorder.summary(time.perf_counter() - start)


def _demonstrator(scene: Scene, policy: Policy | Callable[[], Policy] | None) -> Policy:
    """The policy that demonstrates: given, made by a factory, or the scene's expert."""
    if policy is None:
        return scene.expert()
    if callable(policy) and not hasattr(policy, "select_action"):
        return policy()
    return policy  # type: ignore[return-value]


def _play_episode(
    scene: Scene,
    demonstrator: Policy,
    xy: tuple[float, float] | None,
    seed: int,
    limit: int,
) -> list[dict[str, np.ndarray | str]] | None:
    """One episode's frames, or None when it did not succeed (a rejected placement or an
    unstable simulation raises)."""
    from pytest_pbs.sim.base import SimulationError

    episode: list[dict[str, np.ndarray | str]] = []
    observation = scene.reset(xy, seed)
    demonstrator.reset()
    for _ in range(limit):
        action = np.asarray(demonstrator.select_action(observation), dtype=np.float32)
        if not np.all(np.isfinite(action)):
            raise SimulationError(f"non-finite action {action.tolist()}")
        frame: dict[str, np.ndarray | str] = {
            image_key(c): np.asarray(observation[image_key(c)], dtype=np.uint8)
            for c in scene.camera_names
        }
        frame[STATE_KEY] = np.asarray(observation[STATE_KEY], dtype=np.float32)
        frame[ACTION_KEY] = action.reshape(-1)
        frame[TASK_KEY] = str(observation.get(TASK_KEY, scene.instruction))
        episode.append(frame)
        observation, done = scene.step(action)
        if done:
            break
    return episode if episode and scene.success() else None


class _Recorder:
    """The dataset being written (created with the first kept episode) and the counts."""

    def __init__(
        self, scene: Scene, root: Path, repo_id: str, fps: int | None, resume: bool
    ) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.scene, self.root, self.repo_id = scene, root, repo_id
        self.rate = round(scene.control_hz) if fps is None else int(fps)
        self.dataset: Any = None
        if root.exists():
            if not resume:
                raise PbsInputError(f"dataset root {root} exists already; choose a new folder")
            if not (root / "meta" / "info.json").is_file():
                raise PbsInputError(f"{root} exists but is not a LeRobotDataset; cannot resume")
            self.dataset = LeRobotDataset(repo_id, root=root)
        self.kept = self.failed = self.rejected = self.frames = 0
        self.placements: list[tuple[float | None, float | None, int]] = []

    def add(
        self,
        episode: list[dict[str, np.ndarray | str]] | None,
        xy: tuple[float, float] | None,
        seed: int,
    ) -> None:
        """Keep a successful episode (count a failed one)."""
        if episode is None:
            self.failed += 1
            return
        if self.dataset is None:
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            first = {k: v for k, v in episode[0].items() if k != TASK_KEY}
            features = dataset_features(self.scene, first)
            self.dataset = LeRobotDataset.create(
                self.repo_id, self.rate, root=self.root, features=features, use_videos=False
            )
        for frame in episode:
            self.dataset.add_frame(frame)
        self.dataset.save_episode()
        self.kept += 1
        self.frames += len(episode)
        self.placements.append((None, None, seed) if xy is None else (xy[0], xy[1], seed))

    def finalize(self) -> None:
        """Close the dataset's files (lerobot writes its parquet footers here)."""
        if self.dataset is not None and hasattr(self.dataset, "finalize"):
            self.dataset.finalize()

    def summary(self, wall_time: float) -> RecordSummary:
        """What was recorded."""
        return RecordSummary(
            root=self.root,
            repo_id=self.repo_id,
            episodes_kept=self.kept,
            episodes_failed=self.failed,
            episodes_rejected=self.rejected,
            frames=self.frames,
            wall_time=wall_time,
            placements=self.placements,
        )
