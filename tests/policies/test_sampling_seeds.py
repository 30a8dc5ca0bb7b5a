"""The rollout seed reaches a sampling LeRobot policy: a slot's actions follow from its seed
alone, batched or not, whatever shares its forward pass, run after run.

The sampling policy is ``synthetic_policies.untrained_diffusion_checkpoint``:
lerobot's own DiffusionPolicy (DDPM noise at every denoising step, a two-observation history)
with random weights, built here.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("lerobot")

# torch's compiler stack (triton) crashes if first imported after Mesa rendered in the process
with contextlib.suppress(ImportError):
    import torchvision.ops  # noqa: F401

from synthetic_policies import (
    IMAGE_KEY,
    synthetic_noisy_policy,
    untrained_diffusion_checkpoint,
)

from pytest_pbs.policies.base import SlotErrors
from pytest_pbs.policies.lerobot import LeRobotPolicy, load_checkpoint, load_policy
from pytest_pbs.policies.lerobot.sampling import (
    DiffusionChunks,
    SeededPerSlot,
    chunk_generator,
)

REPO = Path(__file__).resolve().parents[2]
ACT = REPO / "examples" / "checkpoints" / "act_tabletop"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def diffusion_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    torch.set_num_threads(1)
    return untrained_diffusion_checkpoint(tmp_path_factory.mktemp("untrained_diffusion"))


@pytest.fixture(scope="module")
def diffusion(diffusion_dir: Path) -> LeRobotPolicy:
    policy = load_policy(diffusion_dir)
    assert isinstance(policy, LeRobotPolicy)
    return policy


def _observations(count: int, seed: int = 0) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    return [
        {
            IMAGE_KEY: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
            "observation.state": rng.normal(size=4).astype(np.float32),
            "task": "put the cube in the bowl",
        }
        for _ in range(count)
    ]


def _alone(policy: Any, seed: int, observations: list[dict[str, Any]]) -> np.ndarray:
    policy.reset(seed=seed)
    return np.array([policy.select_action(o) for o in observations])


def _lockstep(
    policy: Any, seeds: dict[int, int], observations: dict[int, list[dict[str, Any]]]
) -> dict[int, np.ndarray]:
    for slot, seed in seeds.items():
        policy.reset_slot(slot, seed=seed)
    steps = len(next(iter(observations.values())))
    got: dict[int, list[np.ndarray]] = {slot: [] for slot in seeds}
    for t in range(steps):
        actions = policy.select_actions({slot: observations[slot][t] for slot in seeds})
        for slot, action in actions.items():
            got[slot].append(action)
    return {slot: np.array(a) for slot, a in got.items()}


def test_the_untrained_diffusion_policy_samples_and_is_routed(diffusion: LeRobotPolicy) -> None:
    assert isinstance(diffusion._sampler, DiffusionChunks)
    assert diffusion.max_slots is None and diffusion.sync_period == 8
    assert diffusion.reads_next_observation(0)  # a history of 2: every step is kept
    steps = _observations(1) * 12
    # the same observations, other seeds: other actions (the policy does sample)
    assert not np.allclose(_alone(diffusion, 1, steps), _alone(diffusion, 2, steps))


def test_same_seed_same_actions_whatever_torch_global_state(
    diffusion: LeRobotPolicy, diffusion_dir: Path
) -> None:
    import torch

    steps = [o for o in _observations(2, seed=3) for _ in range(6)]  # 12 steps, 2 chunks
    torch.manual_seed(123)
    first = _alone(diffusion, 7, steps)
    torch.manual_seed(456)
    torch.randn(1000)
    again = _alone(diffusion, 7, steps)
    reloaded = _alone(load_policy(diffusion_dir), 7, steps)  # another adapter, a fresh load
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, reloaded)


def test_a_slot_gives_its_unbatched_actions_whatever_its_batch_mates(
    diffusion: LeRobotPolicy,
) -> None:
    frames = _observations(9, seed=5)
    streams = {0: frames[0:3] * 4, 1: frames[3:6] * 4, 2: frames[6:9] * 4}  # 12 steps each
    seeds = {0: 11, 1: 12, 2: 13}
    alone = {slot: _alone(diffusion, seeds[slot], streams[slot]) for slot in seeds}
    calls = diffusion.inference_calls
    together = _lockstep(diffusion, seeds, streams)
    assert diffusion.inference_calls - calls == 2  # one forward pass per chunk of 8, all slots
    # the same episodes in other slots, with another mate
    swapped = _lockstep(diffusion, {5: seeds[2], 3: seeds[0]}, {5: streams[2], 3: streams[0]})
    for slot in seeds:
        np.testing.assert_allclose(together[slot], alone[slot], atol=1e-5)
    np.testing.assert_allclose(swapped[5], alone[2], atol=1e-5)
    np.testing.assert_allclose(swapped[3], alone[0], atol=1e-5)


def test_exact_batches_give_each_slot_its_unbatched_actions_to_the_bit(
    diffusion: LeRobotPolicy,
) -> None:
    """``exact_batches``: one forward pass per slot, so batch mates change no bit (a shared
    pass only matches to the last bits, which LIBERO's contacts turn into another rollout)."""
    frames = _observations(6, seed=6)
    streams = {0: frames[0:2] * 4, 1: frames[2:4] * 4, 2: frames[4:6] * 4}  # 8 steps, 1 chunk
    seeds = {0: 41, 1: 42, 2: 43}
    alone = {slot: _alone(diffusion, seeds[slot], streams[slot]) for slot in seeds}
    diffusion.exact_batches = True
    try:
        calls = diffusion.inference_calls
        together = _lockstep(diffusion, seeds, streams)
        assert diffusion.inference_calls - calls == 3  # one pass per slot, not one for all
    finally:
        diffusion.exact_batches = False
    for slot in seeds:
        np.testing.assert_array_equal(together[slot], alone[slot])


def test_stateless_chunks_match_an_episodes_chunks(diffusion: LeRobotPolicy) -> None:
    """What ``pytest-pbs serve`` answers for ``[seed, 0]`` is the episode's first chunk."""
    frame = _observations(1, seed=8)[0]
    episode = _alone(diffusion, 21, [frame] * 8)
    chunks = diffusion.predict_chunks([_observations(1, seed=9)[0], frame], [(4, 0), (21, 0)])
    np.testing.assert_allclose(chunks[1], episode, atol=1e-5)


def test_a_misfit_observation_fails_only_its_slot(diffusion: LeRobotPolicy) -> None:
    good, bad = _observations(2)
    bad = dict(bad, **{IMAGE_KEY: np.zeros((32, 32, 3), dtype=np.uint8)})
    diffusion.reset_slot(0, seed=1)
    diffusion.reset_slot(1, seed=2)
    with pytest.raises(SlotErrors) as info:
        diffusion.select_actions({0: good, 1: bad})
    assert set(info.value.errors) == {1} and set(info.value.actions) == {0}


def test_chunk_generators_are_independent_streams() -> None:
    import torch

    draws = {
        (seed, chunk): torch.randn(4, generator=chunk_generator(seed, chunk))
        for seed in (0, 1)
        for chunk in (0, 1)
    }
    assert torch.equal(draws[(0, 0)], torch.randn(4, generator=chunk_generator(0, 0)))
    values = [tuple(v.tolist()) for v in draws.values()]
    assert len(set(values)) == 4


@pytest.mark.skipif(not (ACT / "config.json").is_file(), reason="no bundled checkpoint")
def test_an_unknown_sampling_type_runs_each_slot_under_its_own_seed() -> None:
    policy, pre, post = load_checkpoint(ACT)
    noisy = LeRobotPolicy(synthetic_noisy_policy(policy), pre, post, path="synthetic_noisy")
    assert isinstance(noisy._sampler, SeededPerSlot)
    frames = _observations(2, seed=4)
    streams = {0: [frames[0]] * 10, 1: [frames[1]] * 10}
    alone = {0: _alone(noisy, 31, streams[0]), 1: _alone(noisy, 32, streams[1])}
    together = _lockstep(noisy, {0: 31, 1: 32}, streams)
    for slot in (0, 1):
        np.testing.assert_allclose(together[slot], alone[slot], atol=1e-5)
    assert not np.allclose(alone[0], _alone(noisy, 33, streams[0]))


@pytest.mark.sim
def test_rollouts_in_the_scene_are_the_same_batched_and_unbatched(
    diffusion: LeRobotPolicy,
) -> None:
    """Whole rollouts of the tabletop (the scene and the policy seeded per rollout): the final
    states of B = 3 lockstep rollouts are those of the same rollouts one at a time."""
    from pytest_pbs.sim import load_scene  # sets MUJOCO_GL before mujoco is imported

    pytest.importorskip("mujoco")
    jobs = [((-0.22, 0.22), 1), ((-0.22, 0.22), 2), ((0.22, -0.22), 3)]
    scenes = [load_scene("tabletop", image_size=64) for _ in jobs]
    try:
        alone = [_scene_rollout(diffusion, scenes[0], {0: job})[0] for job in jobs]
        together = _scene_rollout(diffusion, scenes[0], dict(enumerate(jobs)), scenes)
    finally:
        for scene in scenes:
            scene.close()
    for i in range(len(jobs)):
        assert alone[i][0] == together[i][0]  # success
        np.testing.assert_allclose(alone[i][1], together[i][1], atol=1e-4)
    assert not np.allclose(alone[0][1], alone[1][1])


def _scene_rollout(
    policy: LeRobotPolicy,
    scene: Any,
    jobs: dict[int, tuple[tuple[float, float], int]],
    scenes: list[Any] | None = None,
    horizon: int = 16,
) -> dict[int, tuple[bool, np.ndarray]]:
    """Lockstep rollouts of ``jobs`` (slot -> (position, seed)) for ``horizon`` steps."""
    by_slot = {slot: (scenes[slot] if scenes else scene) for slot in jobs}
    observations = {}
    for slot, (xy, seed) in jobs.items():
        observations[slot] = by_slot[slot].reset(xy, seed)
        policy.reset_slot(slot, seed=seed)
    for _ in range(horizon):
        actions = policy.select_actions(observations)
        for slot, action in actions.items():
            observations[slot], _ = by_slot[slot].step(action)
    return {
        slot: (bool(by_slot[slot].success()), np.asarray(observations[slot]["observation.state"]))
        for slot in jobs
    }


def test_a_served_sampling_checkpoint_acts_as_it_does_in_process(
    diffusion: LeRobotPolicy,
) -> None:
    """``pytest-pbs serve`` takes each request's ``[seed, chunk index]`` (its metadata says
    ``capabilities.seed``), so a client's slot seeded ``s`` gets the in-process actions of an
    episode seeded ``s``; a history of one observation, as the server keeps no state."""
    pytest.importorskip("websockets")
    from pytest_pbs.policies.remote import LiberoObservationMapping, RemotePolicy
    from pytest_pbs.policies.serve import LeRobotChunkInfer, OpenpiPolicyServer

    frame = _observations(1, seed=12)[0]
    served = LeRobotChunkInfer(diffusion)
    with OpenpiPolicyServer(served, max_batch=4) as server:
        mapping = LiberoObservationMapping(image_camera="front", size=64, state_dim=None)
        client = RemotePolicy(server.uri, mapping=mapping, action_dim=4)
        assert client.metadata["capabilities"]["seed"] is True
        client.reset(seed=41)
        remote = np.array([client.select_action(frame) for _ in range(16)])
        client.close()
    # in-process: the same two chunks, each from the observation alone (fresh history)
    local = diffusion.predict_chunks([frame, frame], [(41, 0), (41, 1)]).reshape(-1, 4)
    np.testing.assert_allclose(remote, local, atol=1e-5)
    assert not np.allclose(remote[:8], remote[8:])  # chunk 1 draws other noise than chunk 0
