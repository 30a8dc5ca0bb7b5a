"""Expert episodes written as a LeRobotDataset, read back through lerobot's own API."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.errors import PbsInputError

pytestmark = pytest.mark.sim


class _Hold:
    """Test double: a policy that never moves (every episode fails)."""

    def __init__(self) -> None:
        self.state: np.ndarray | None = None

    def reset(self) -> None:
        self.state = None

    def select_action(self, observation: dict) -> np.ndarray:  # type: ignore[type-arg]
        if self.state is None:
            self.state = np.asarray(observation["observation.state"][:3], dtype=np.float64)
        return np.array([*self.state, -1.0])


@pytest.fixture
def small_scene():  # type: ignore[no-untyped-def]
    from pytest_pbs.sim import load_scene  # sets MUJOCO_GL before mujoco is imported

    pytest.importorskip("mujoco")
    pytest.importorskip("lerobot")

    scene = load_scene("tabletop", image_size=32)
    yield scene
    scene.close()


def test_expert_episodes_round_trip(small_scene, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from pytest_pbs.core.seeding import Position
    from pytest_pbs.mitigation.datasets import record_episodes

    root = tmp_path / "demos"
    placements = [(-0.22, 0.22, 5), Position(x=0.15, y=0.2, seed=7, k=0), None]
    summary = record_episodes(small_scene, placements, root, repo_id="test/demos")
    assert summary.episodes_kept == 3 and summary.episodes_failed == 0
    assert summary.placements == [(-0.22, 0.22, 5), (0.15, 0.2, 7), (None, None, 2)]

    dataset = LeRobotDataset("test/demos", root=root)
    assert dataset.num_episodes == 3
    assert dataset.num_frames == summary.frames == len(dataset)
    assert dataset.fps == 20
    frame = dataset[0]
    assert tuple(frame["observation.images.front"].shape) == (3, 32, 32)
    assert tuple(frame["observation.state"].shape) == (4,)
    assert tuple(frame["action"].shape) == (4,)
    assert frame["task"] == small_scene.instruction
    # The recorded first action is the expert's first action from the same start.
    small_scene.reset((-0.22, 0.22), 5)
    expert = small_scene.expert()
    first = expert.select_action(small_scene.reset((-0.22, 0.22), 5))
    np.testing.assert_allclose(frame["action"].numpy(), first, atol=1e-6)


def test_failed_episodes_are_not_kept(small_scene, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from pytest_pbs.mitigation.datasets import record_episodes

    summary = record_episodes(
        small_scene, [(-0.22, 0.22, 1)], tmp_path / "none", policy=_Hold(), horizon=5
    )
    assert summary.episodes_kept == 0 and summary.episodes_failed == 1
    assert not (tmp_path / "none").exists()


def test_existing_root_is_refused(small_scene, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from pytest_pbs.mitigation.datasets import record_episodes

    with pytest.raises(PbsInputError, match="exists already"):
        record_episodes(small_scene, [None], tmp_path)
