"""The diffusion recipe's pieces (``examples/train_diffusion.py``): action chunks padded at the
episodes' ends, the EMA of the weights, and a short run written, packaged and loaded back."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")
pytest.importorskip("diffusers")
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples"))

import train_diffusion  # type: ignore[import-not-found]  # noqa: E402


def test_chunks_stay_inside_their_episode_and_mark_the_padding() -> None:
    episodes = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    index, pad = train_diffusion._chunk_index(episodes, horizon=3)
    for frame in range(len(episodes)):
        last = max(np.flatnonzero(episodes == episodes[frame]))
        for j in range(3):
            assert index[frame, j] == min(frame + j, last)
            assert pad[frame, j] == (frame + j > last)


def test_ema_follows_its_formula_and_copies_integer_buffers() -> None:
    module = torch.nn.BatchNorm1d(2)
    ema = train_diffusion._Ema(module, decay=0.9)
    start = ema.shadow["weight"].clone()
    with torch.no_grad():
        module.weight.add_(1.0)
    module.num_batches_tracked.fill_(5)
    ema.update(module, step=100)  # decay min(0.9, 101 / 110) = 0.9
    assert torch.allclose(ema.shadow["weight"], 0.9 * start + 0.1 * module.weight)
    assert int(ema.shadow["num_batches_tracked"]) == 5


@pytest.mark.slow
def test_a_short_run_packages_into_a_checkpoint_lerobot_loads(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 40
    stats = {}
    for key, shape in (("observation.images.front", (3, 1, 1)), ("observation.state", (4,))):
        for name, value in (("mean", 0.5), ("std", 0.2), ("min", 0.0), ("max", 1.0)):
            stats[f"stats::{key}::{name}"] = np.full(shape, value, np.float32)
    for name, value in (("mean", 0.0), ("std", 1.0), ("min", -1.0), ("max", 1.0)):
        stats[f"stats::action::{name}"] = np.full((4,), value, np.float32)
    npz = tmp_path / "demos.npz"
    np.savez(
        npz,
        images=rng.integers(0, 255, (n, 64, 64, 3), dtype=np.uint8),
        states=rng.uniform(0, 1, (n, 4)).astype(np.float32),
        actions=rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        episodes=np.repeat(np.arange(2), n // 2),
        **stats,
    )
    settings = {"steps": 2, "batch_size": 2, "warmup_steps": 1}
    summary = train_diffusion.train(npz, tmp_path / "raw", "cpu", seed=3, settings=settings)
    assert summary["steps"] == 2 and summary["policy"] == "diffusion"
    out = train_diffusion.package(tmp_path / "raw", npz, tmp_path / "ckpt")

    from pytest_pbs.policies.lerobot_policy import load_checkpoint

    policy, _, _ = load_checkpoint(out)
    assert type(policy).__name__ == "DiffusionPolicy"
    assert policy.config.num_inference_steps == 10
    assert json.loads((out / "train_summary.json").read_text())["seed"] == 3
    from safetensors.torch import load_file

    # The shipped weights are the raw run's fp16 EMA weights, unchanged.

    shipped = load_file(str(out / "model.safetensors"))
    shards: dict[str, torch.Tensor] = {}
    for shard in sorted((tmp_path / "raw").glob("shard-*.safetensors")):
        shards.update(load_file(str(shard)))
    assert set(shipped) == set(shards)
    assert all(torch.equal(shipped[k], shards[k]) for k in shards)
