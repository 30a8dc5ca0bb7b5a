"""The training recipe's pieces (``examples/train_policy.py``): the random-shift augmentation
and the fp16 shards that come back from the GPU machine."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples"))

import train_policy  # type: ignore[import-not-found]  # noqa: E402


def test_random_shift_is_a_crop_of_the_edge_padded_image() -> None:
    frames = torch.arange(2 * 3 * 5 * 6, dtype=torch.float32).reshape(2, 3, 5, 6)
    pad = 2
    shifted = train_policy.random_shift(frames, pad, np.random.default_rng(7))
    offsets = np.random.default_rng(7).integers(0, 2 * pad + 1, (2, 2))
    padded = np.pad(frames.numpy(), ((0, 0), (0, 0), (pad, pad), (pad, pad)), mode="edge")
    for b, (dy, dx) in enumerate(offsets):
        np.testing.assert_array_equal(shifted[b].numpy(), padded[b, :, dy : dy + 5, dx : dx + 6])
    assert shifted.shape == frames.shape


def test_raw_weights_read_shards_and_the_fp32_file_alike(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    model = torch.nn.Sequential(torch.nn.Linear(40, 30), torch.nn.Linear(30, 3))
    whole, sharded = tmp_path / "whole", tmp_path / "sharded"
    whole.mkdir()
    sharded.mkdir()
    save_file(
        {k: v.contiguous() for k, v in model.state_dict().items()}, str(whole / "model.safetensors")
    )
    save_file({}, str(sharded / "model.safetensors"))
    train_policy._write_shards(model, sharded, limit_bytes=2_000)
    assert len(list(sharded.glob("shard-*.safetensors"))) >= 2
    assert not (sharded / "model.safetensors").exists()
    a, b = train_policy._raw_weights(whole), train_policy._raw_weights(sharded)
    assert a.keys() == b.keys()
    for name in a:
        assert b[name].dtype == torch.float32
        np.testing.assert_allclose(a[name].numpy(), b[name].numpy(), atol=2e-3, rtol=1e-3)
