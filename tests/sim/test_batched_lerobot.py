"""The bundled LeRobot policy behind the batched interface: one forward pass, queues per slot."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.policies.base import BatchedPolicy, SlotErrors
from pytest_pbs.run.rollout import RolloutJob, run_rollouts

# torch's compiler stack (triton) crashes if first imported after Mesa rendered in the process
with contextlib.suppress(ImportError):
    import torchvision.ops  # noqa: F401

REPO = Path(__file__).resolve().parents[2]
CHECKPOINT = REPO / "examples" / "checkpoints" / "act_tabletop"
IMAGE_SIZE = 64

pytestmark = [
    pytest.mark.sim,
    pytest.mark.skipif(not (CHECKPOINT / "config.json").is_file(), reason="no bundled checkpoint"),
]


@pytest.fixture(scope="module")
def scenes():  # type: ignore[no-untyped-def]
    from pytest_pbs.sim import load_scene

    pytest.importorskip("mujoco")
    made = [load_scene("tabletop", image_size=IMAGE_SIZE) for _ in range(3)]
    yield made
    for scene in made:
        scene.close()


@pytest.fixture(scope="module")
def bundled(scenes):  # type: ignore[no-untyped-def]
    pytest.importorskip("lerobot")
    from pytest_pbs.policies.lerobot_policy import load_policy

    os.environ["HF_HUB_OFFLINE"] = "1"
    return load_policy(CHECKPOINT, scene=scenes[0], num_threads=1)


class PlainView:
    """The adapter seen through its one-episode interface only (the unbatched path)."""

    def __init__(self, policy) -> None:  # type: ignore[no-untyped-def]
        self.policy = policy

    def reset(self) -> None:
        self.policy.reset()

    def select_action(self, observation):  # type: ignore[no-untyped-def]
        return self.policy.select_action(observation)


JOBS = [RolloutJob((-0.22, 0.22), 1), RolloutJob((0.1, -0.1), 2), RolloutJob(None, 3)]


def test_b1_batched_path_is_identical_to_the_plain_path(bundled, scenes) -> None:  # type: ignore[no-untyped-def]
    assert isinstance(bundled, BatchedPolicy) and bundled.max_slots is None
    assert bundled.sync_period == 10
    plain = run_rollouts(scenes[:1], PlainView(bundled), JOBS, horizon=25)
    batched = run_rollouts(scenes[:1], bundled, JOBS, horizon=25)
    for a, b in zip(plain, batched, strict=True):
        assert (a.failed, a.steps, a.error) == (b.failed, b.steps, b.error)
    # same actions bit for bit: replay both paths on one observation sequence
    observation = scenes[0].reset((-0.22, 0.22), 1)
    bundled.reset()
    ours = [bundled.select_action(observation) for _ in range(12)]
    bundled.reset_slot(0)
    theirs = [bundled.select_actions({0: observation})[0] for _ in range(12)]
    np.testing.assert_array_equal(np.array(ours), np.array(theirs))


def test_frames_the_policy_does_not_read_are_not_rendered(bundled, scenes, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    blind = {"steps": 0}
    real = scenes[0].step_without_images

    def counting(action):  # type: ignore[no-untyped-def]
        blind["steps"] += 1
        return real(action)

    monkeypatch.setattr(scenes[0], "step_without_images", counting)
    drawn = run_rollouts(scenes[:1], PlainView(bundled), JOBS, horizon=25)  # renders every step
    assert blind["steps"] == 0
    lazy = run_rollouts(scenes[:1], bundled, JOBS, horizon=25)
    assert [(r.failed, r.steps, r.error) for r in drawn] == [
        (r.failed, r.steps, r.error) for r in lazy
    ]
    steps = sum(r.steps for r in lazy)
    # one observation per chunk of 10 is read: the other nine steps are not drawn
    assert steps - len(JOBS) * 3 <= blind["steps"] < steps


def test_slots_keep_their_own_chunks(bundled, scenes) -> None:  # type: ignore[no-untyped-def]
    first = scenes[0].reset((-0.22, 0.22), 1)
    second = scenes[1].reset((0.1, -0.1), 2)
    alone = {}
    for slot, observation in ((0, first), (1, second)):
        bundled.reset_slot(slot)
        alone[slot] = [bundled.select_actions({slot: observation})[slot] for _ in range(15)]
    calls = bundled.inference_calls
    bundled.reset_slot(0)
    bundled.reset_slot(1)
    together = {0: [], 1: []}
    for _ in range(15):
        actions = bundled.select_actions({0: first, 1: second})
        together[0].append(actions[0])
        together[1].append(actions[1])
    assert bundled.inference_calls - calls == 2  # one forward pass per chunk of 10, both slots
    for slot in (0, 1):
        np.testing.assert_allclose(np.array(together[slot]), np.array(alone[slot]), atol=1e-5)
    assert not np.allclose(np.array(together[0]), np.array(together[1]))


def test_a_misshapen_observation_fails_only_its_slot(bundled, scenes) -> None:  # type: ignore[no-untyped-def]
    good = scenes[0].reset((-0.22, 0.22), 1)
    bad = dict(good)
    bad["observation.images.front"] = np.zeros((32, 32, 3), dtype=np.uint8)
    bundled.reset_slot(0)
    bundled.reset_slot(1)
    with pytest.raises(SlotErrors) as info:
        bundled.select_actions({0: good, 1: bad})
    assert set(info.value.errors) == {1} and set(info.value.actions) == {0}
    assert "(3, 32, 32)" in str(info.value.errors[1])


def test_lockstep_b3_gives_the_outcomes_of_b1(bundled, scenes) -> None:  # type: ignore[no-untyped-def]
    one = run_rollouts(scenes[:1], bundled, JOBS, horizon=30)
    three = run_rollouts(scenes[:3], bundled, JOBS, horizon=30)
    assert [(r.failed, r.steps, r.error) for r in one] == [
        (r.failed, r.steps, r.error) for r in three
    ]


@pytest.mark.slow
def test_loading_imports_only_the_checkpoints_policy_type() -> None:
    code = (
        "import sys\n"
        "from pytest_pbs.policies.lerobot_policy import load_checkpoint\n"
        f"load_checkpoint({str(CHECKPOINT)!r})\n"
        "print(sorted(k for k in sys.modules if k.startswith('lerobot.policies.')"
        " and k.count('.') == 2))\n"
        "print('transformers' in sys.modules, 'sklearn' in sys.modules)\n"
        "from lerobot.policies import DiffusionConfig\n"  # the package still works in full
        "import lerobot.processor\n"
        "print('deferred', DiffusionConfig.__name__, "
        "lerobot.processor.TokenizerProcessorStep.__name__)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    ).stdout
    loaded = out.splitlines()[-3]
    assert "lerobot.policies.act" in loaded and "groot" not in loaded and "pi0" not in loaded
    # ACT's processors need no tokenizer: lerobot.processor's names load one module at a time
    assert out.splitlines()[-2] == "False False"
    assert out.splitlines()[-1] == "deferred DiffusionConfig TokenizerProcessorStep"


@pytest.mark.slow
def test_a_processor_step_from_a_module_not_yet_imported_still_loads(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json
    import shutil

    checkpoint = tmp_path / "act"
    shutil.copytree(CHECKPOINT, checkpoint)
    post = checkpoint / "policy_postprocessor.json"
    pipeline = json.loads(post.read_text())
    # a step registered by lerobot.processor.gym_action_processor, which ACT never imports
    pipeline["steps"].append({"registry_name": "numpy2torch_action_processor", "config": {}})
    post.write_text(json.dumps(pipeline))
    code = (
        "from pytest_pbs.policies.lerobot_policy import load_checkpoint\n"
        f"_, _, post = load_checkpoint({str(checkpoint)!r})\n"
        "print([type(step).__name__ for step in post.steps][-1])\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    ).stdout
    assert out.splitlines()[-1] == "Numpy2TorchActionProcessorStep"
