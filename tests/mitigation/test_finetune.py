"""LoRA fine-tuning with peft on a real (small) LeRobot ACT: frozen base, saved adapter, reload."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.errors import PbsInputError

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def _weights(path: Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    return load_file(str(path / "model.safetensors"))


def test_finetune_trains_only_the_adapter(
    tiny_base: Path, tiny_dataset: Path, tmp_path: Path
) -> None:
    from pytest_pbs.mitigation.finetune import FinetuneSettings, adapter_base_path, finetune

    before = _weights(tiny_base)
    out = tmp_path / "adapter"
    settings = FinetuneSettings(steps=30, batch_size=8, mix=0.0, lr=5e-3, rank=4, alpha=8)
    summary = finetune(tiny_base, [tiny_dataset], out, settings, log=lambda line: None)
    assert (out / "adapter_config.json").is_file()
    assert (out / "adapter_model.safetensors").is_file()
    assert (out / "policy_preprocessor.json").is_file()
    config = json.loads((out / "adapter_config.json").read_text())
    assert config["r"] == 4 and config["lora_alpha"] == 8
    assert set(config["target_modules"]) == {"linear1", "linear2", "out_proj"}
    assert adapter_base_path(out) == tiny_base.resolve()
    assert json.loads((out / "config.json").read_text())["use_peft"] is True
    assert 0 < summary.trainable_parameters < summary.total_parameters / 10
    # the base checkpoint is untouched
    after = _weights(tiny_base)
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_mixing_needs_the_original_data(
    tiny_base: Path, tiny_dataset: Path, tmp_path: Path
) -> None:
    from pytest_pbs.mitigation.finetune import FinetuneSettings, finetune

    with pytest.raises(PbsInputError, match=r"--mix 0\.3 needs --original"):
        finetune(tiny_base, [tiny_dataset], tmp_path / "a", FinetuneSettings(mix=0.3))
    with pytest.raises(PbsInputError, match="not a LeRobot checkpoint"):
        finetune(tmp_path, [tiny_dataset], tmp_path / "b", FinetuneSettings(mix=0.0))
