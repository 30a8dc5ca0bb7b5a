"""A checkpoint's processor pipelines may name registered steps only: a step naming a class to
import (``subprocess.Popen``) is refused before lerobot reads the file, wherever a checkpoint
is loaded (``load_policy``, ``--pbs-policy`` through ``open_policy``, ``pytest-pbs serve``)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies import open_policy
from pytest_pbs.policies.lerobot_policy import load_policy  # the old path too

REPO = Path(__file__).resolve().parents[2]
BUNDLED = REPO / "examples" / "checkpoints" / "act_tabletop"

needs_checkpoint = pytest.mark.skipif(
    not (BUNDLED / "config.json").is_file(), reason="bundled checkpoint not trained yet"
)


def _planted(tmp_path: Path, file: str, step: dict[str, object]) -> Path:
    """The bundled checkpoint with ``step`` added to the pipeline ``file`` (weights linked)."""
    folder = tmp_path / "planted"
    folder.mkdir()
    for item in BUNDLED.iterdir():
        if item.name == "model.safetensors":
            (folder / item.name).symlink_to(item)
        else:
            shutil.copy(item, folder / item.name)
    pipeline = json.loads((folder / file).read_text())
    pipeline["steps"].insert(0, step)
    (folder / file).write_text(json.dumps(pipeline))
    return folder


def _popen_step(marker: Path) -> dict[str, object]:
    command = [sys.executable, "-c", f"open({str(marker)!r}, 'w').write('ran')"]
    return {"class": "subprocess.Popen", "config": {"args": command}}


@needs_checkpoint
@pytest.mark.parametrize("file", ["policy_preprocessor.json", "policy_postprocessor.json"])
def test_a_step_naming_a_class_is_refused_and_never_runs(tmp_path: Path, file: str) -> None:
    marker = tmp_path / "ran"
    folder = _planted(tmp_path, file, _popen_step(marker))
    with pytest.raises(PbsInputError, match=rf"{file}: step 0 names the class 'subprocess.Popen'"):
        load_policy(folder)
    with pytest.raises(PbsInputError, match="registered processor steps only"):
        open_policy(str(folder))  # what --pbs-policy=CKPT does
    assert not marker.exists()


@needs_checkpoint
def test_pytest_pbs_serve_refuses_it_too(tmp_path: Path) -> None:
    from pytest_pbs.policies.serve import load_served_policy

    marker = tmp_path / "ran"
    folder = _planted(tmp_path, "policy_preprocessor.json", _popen_step(marker))
    with pytest.raises(PbsInputError, match=r"subprocess\.Popen"):
        load_served_policy(str(folder))
    assert not marker.exists()


@needs_checkpoint
@pytest.mark.parametrize(
    "state_file",
    ["../../model.safetensors", "/etc/hostname", "notes.txt", "missing.safetensors"],
)
def test_a_state_file_outside_the_folder_or_not_safetensors_is_refused(
    tmp_path: Path, state_file: str
) -> None:
    step = {"registry_name": "normalizer_processor", "config": {}, "state_file": state_file}
    folder = _planted(tmp_path, "policy_postprocessor.json", step)
    (folder / "notes.txt").write_text("x")
    with pytest.raises(PbsInputError, match=r"state file .*\.safetensors file inside"):
        load_policy(folder)


@needs_checkpoint
def test_the_bundled_pipelines_pass_the_review() -> None:
    from pytest_pbs.policies.lerobot.checkpoint import review_pipeline_files

    review_pipeline_files(BUNDLED)


@pytest.mark.parametrize(
    "content",
    ["[1, 2]", '{"steps": {"a": 1}}', '{"steps": ["normalizer_processor"]}', "not json"],
)
def test_a_file_that_is_no_pipeline_is_refused(tmp_path: Path, content: str) -> None:
    from pytest_pbs.policies.lerobot.checkpoint import review_pipeline_file

    path = tmp_path / "policy_preprocessor.json"
    path.write_text(content)
    with pytest.raises(PbsInputError, match=r"policy_preprocessor\.json"):
        review_pipeline_file(path)


def test_a_pickle_adapter_beside_a_processors_safetensors_is_refused(tmp_path: Path) -> None:
    from pytest_pbs.policies.weights import check_weight_files

    (tmp_path / "adapter_model.bin").write_bytes(b"\x80\x04not really a pickle")
    (tmp_path / "policy_preprocessor_step_3_normalizer_processor.safetensors").write_bytes(b"")
    with pytest.raises(PbsInputError, match=r"adapter_model\.bin.*can run arbitrary code"):
        check_weight_files(tmp_path, allow_pickle=False)
    (tmp_path / "adapter_model.safetensors").write_bytes(b"")
    check_weight_files(tmp_path, allow_pickle=False)


@pytest.mark.parametrize("base", ["lerobot/act_aloha_sim", "https://example.org/ckpt", "missing"])
def test_an_adapter_whose_base_is_not_a_local_folder_is_refused(tmp_path: Path, base: str) -> None:
    from pytest_pbs.policies.lerobot.loading import adapter_base_path

    adapter = tmp_path / "adapter"
    adapter.mkdir()
    (adapter / "adapter_config.json").write_text(json.dumps({"base_model_name_or_path": base}))
    with pytest.raises(PbsInputError, match="is not a folder here") as caught:
        adapter_base_path(adapter)
    assert base in str(caught.value) and str(adapter) in str(caught.value)


def test_an_adapter_names_its_local_base_relative_to_its_folder(tmp_path: Path) -> None:
    from pytest_pbs.policies.lerobot.loading import adapter_base_path

    (tmp_path / "base").mkdir()
    adapter = tmp_path / "adapter"
    adapter.mkdir()
    (adapter / "adapter_config.json").write_text(json.dumps({"base_model_name_or_path": "../base"}))
    assert adapter_base_path(adapter).resolve() == (tmp_path / "base").resolve()
