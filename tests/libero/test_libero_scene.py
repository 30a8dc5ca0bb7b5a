"""The LIBERO backend (runs from .venv-libero; skips, saying why, from the main .venv)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

# Not ``pytest.importorskip("libero.libero")``: importing LIBERO before pytest_pbs.sim.libero
# has pointed LIBERO_CONFIG_PATH at this venv reads (or prompts for) ~/.libero/config.yaml.
from pytest_pbs.errors import PbsInputError, PbsMissingExtraError  # noqa: E402
from pytest_pbs.run.rollout import run_rollout  # noqa: E402
from pytest_pbs.sim import PlacementRejected, Scene, load_scene  # noqa: E402
from pytest_pbs.sim.libero import (  # noqa: E402
    SUITE_MAX_STEPS,
    ensure_libero_config,
    libero_tasks,
)

try:
    ensure_libero_config()
except PbsMissingExtraError as exc:
    pytest.skip(
        f"LIBERO lives in its own venv (it pins robosuite 1.4.0): run `make setup-libero` and "
        f"`.venv-libero/bin/python -m pytest tests/libero` ({exc})",
        allow_module_level=True,
    )

#: A free spot of libero_spatial task 0 (front right of the table, clear of every object).
FREE = (0.10, 0.35)


@pytest.fixture(scope="module")
def scene() -> Iterator[Any]:
    libero = load_scene(
        "libero", suite="libero_spatial", task_id=0, cameras=("agentview",), image_size=64
    )
    yield libero
    libero.close()


def test_config_written_without_a_prompt() -> None:
    config = ensure_libero_config()
    assert config.exists()
    assert os.environ["LIBERO_CONFIG_PATH"] == str(config.parent)
    assert "bddl_files" in config.read_text()


def test_suites_and_tasks() -> None:
    for suite in SUITE_MAX_STEPS:
        tasks = libero_tasks(suite)
        assert len(tasks) == (90 if suite == "libero_90" else 10)
    name, instruction = libero_tasks("libero_10")[0]
    assert name.startswith("LIVING_ROOM_SCENE") and not instruction[0].isupper()
    with pytest.raises(PbsInputError, match="unknown LIBERO suite"):
        libero_tasks("libero_nope")


def test_init_states_load_without_torch() -> None:
    # The venv has torch (the trained LIBERO policy runs here), but the loader never imports it.
    code = (
        "import os, sys\n"
        "from pytest_pbs.sim.libero import ensure_libero_config, libero_tasks, load_init_states\n"
        "ensure_libero_config()\n"
        "import libero.libero as libero_pkg\n"
        "root = libero_pkg.get_libero_path('init_states')\n"
        "name, _ = libero_tasks('libero_object')[3]\n"
        "s = load_init_states(os.path.join(root, 'libero_object', name + '.pruned_init'))\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print(s.shape[0], s.ndim, bool((s == s).all()))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["50", "2", "True"]


def test_interface_and_observation(scene) -> None:
    assert isinstance(scene, Scene)
    assert scene.instruction.startswith("pick up the black bowl between the plate")
    assert scene.horizon == 220
    obs = scene.reset(FREE, seed=0)
    assert obs["observation.state"].shape == (8,)
    assert obs["observation.state"].dtype == np.float32
    image = obs["observation.images.agentview"]
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8 and image.std() > 5
    assert obs["task"] == scene.instruction
    pos = scene.distractor_position()
    assert pos is not None and np.hypot(pos[0] - FREE[0], pos[1] - FREE[1]) < 0.01
    assert not scene.success()


def test_distractor_is_a_non_target_object(scene) -> None:
    assert scene.distractor == "akita_black_bowl_2"
    assert "akita_black_bowl_1" not in scene.distractor_candidates  # the bowl to pick
    assert "plate_1" not in scene.distractor_candidates  # where it goes
    with pytest.raises(PbsInputError, match="object of interest"):
        load_scene("libero", suite="libero_spatial", task_id=0, distractor="plate_1", cameras=())
    with pytest.raises(PbsInputError, match="not a movable object"):
        load_scene("libero", suite="libero_spatial", task_id=0, distractor="sofa", cameras=())


def test_default_workspace_is_free_table(scene) -> None:
    ws = scene.workspace
    assert -0.5 < ws.xmin < ws.xmax < 0.5 and -0.6 < ws.ymin < ws.ymax < 0.6
    assert scene.is_feasible(*FREE)
    cookies = scene.object_position("cookies_1")
    assert not scene.is_feasible(float(cookies[0]), float(cookies[1]))
    assert not scene.is_feasible(ws.xmax + 0.05, FREE[1])


def test_landing_on_an_object_is_rejected(scene) -> None:
    cookies = scene.object_position("cookies_1")
    plate = scene.object_position("plate_1")
    for spot in ((0.0, 0.0), (float(cookies[0]), float(cookies[1])), tuple(plate[:2])):
        assert not scene.is_feasible(*spot)
        with pytest.raises(PlacementRejected, match="landed on something"):
            scene.reset(spot, seed=0)
    scene.reset(FREE, seed=0)  # and a free spot is still accepted


def test_same_seed_same_state(scene) -> None:
    def run() -> np.ndarray:
        scene.reset(FREE, seed=5)
        for _ in range(5):
            scene.step(np.array([0.3, -0.2, -0.3, 0.0, 0.0, 0.0, -1.0]))
        return scene.physics_state()

    np.testing.assert_array_equal(run(), run())


def _expert_run(scene: Any, xy: tuple[float, float], steps: int, blind: bool = False) -> Any:
    """The expert from ``xy`` for ``steps`` control steps: the state after every step and the
    frames a chunking policy reads (every tenth); ``blind`` draws only those frames."""
    obs = scene.reset(xy, seed=3)
    expert = scene.expert()
    states, frames = [], []
    for t in range(steps):
        if t % 10 == 0:
            frames.append(obs["observation.images.agentview"])
        action = expert.select_action(obs)
        if blind and t % 10 != 9:
            obs, _done = scene.step_without_images(action)
            assert "observation.images.agentview" not in obs
        else:
            obs, _done = scene.step(action)
        states.append(scene.physics_state())
    return np.array(states), np.array(frames)


NEAR = (-0.10, 0.36)  # beside the bowl's far rim, where the fingers go down


def test_a_rollout_depends_on_its_position_and_seed_only(scene) -> None:
    """The same episode after another one (that ended with the gripper closed) and in a
    scene built after numpy's global generator moved on: the same states and frames."""
    first = _expert_run(scene, NEAR, 60)
    _expert_run(scene, FREE, 45)  # ends holding the bowl: the gripper's command is "close"
    again = _expert_run(scene, NEAR, 60)
    np.random.seed(12345)  # noqa: NPY002 (what robosuite and LIBERO draw from)
    other = load_scene(
        "libero", suite="libero_spatial", task_id=0, cameras=("agentview",), image_size=64
    )
    try:
        elsewhere = _expert_run(other, NEAR, 60)
    finally:
        other.close()
    for run in (again, elsewhere):
        np.testing.assert_array_equal(first[0], run[0])
        np.testing.assert_array_equal(first[1], run[1])


def test_frames_nobody_reads_are_not_drawn_and_change_nothing(scene) -> None:
    """Skipped frames, and a top view drawn in between, leave the frames that are drawn
    exactly as they were."""
    drawn = _expert_run(scene, NEAR, 40)
    scene.top_view(512)  # robosuite's own context would have grown its framebuffer here
    before = scene.render_time_total
    blind = _expert_run(scene, NEAR, 40, blind=True)
    np.testing.assert_array_equal(drawn[0], blind[0])
    np.testing.assert_array_equal(drawn[1], blind[1])
    assert scene.render_time_total > before  # the frames read were drawn


def test_rollout_and_removed_distractor(scene) -> None:
    result = run_rollout(scene, _Still(), FREE, seed=1, horizon=5)
    assert result.error is None and result.failed and result.steps == 5
    scene.reset(None, seed=0)
    assert scene.distractor_position() is None


def test_top_view(scene) -> None:
    image = scene.top_view(128)
    assert image.shape == (128, 128, 3) and image.std() > 5
    col, row = scene.world_to_top_view_pixels(0.0, 0.0, 128)
    assert abs(col - 64) < 2 and abs(row - 64) < 2


def test_remote_policy_in_libero(scene) -> None:
    """openpi's LIBERO observation from the real scene, through the server, chunks back."""
    from pytest_pbs.policies.remote import LiberoObservationMapping, RemotePolicy
    from pytest_pbs.policies.serve import OpenpiPolicyServer

    seen: list[dict[str, Any]] = []

    class Recorder:
        def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
            seen.append(obs)
            return {"actions": np.tile([0.0, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0], (10, 1))}

    with (
        OpenpiPolicyServer(Recorder()) as server,
        RemotePolicy(server.uri, mapping=LiberoObservationMapping()) as client,
    ):
        result = run_rollout(scene, client, FREE, seed=0, horizon=7)
    assert result.error is None and result.steps == 7
    assert len(seen) == 2  # replans every 5 steps
    first = seen[0]
    assert first["observation/image"].shape == (224, 224, 3)
    assert first["observation/wrist_image"].max() == 0  # no wrist camera in this scene
    assert first["observation/state"].shape == (8,)
    assert first["prompt"] == scene.instruction


class _Still:
    def reset(self) -> None:
        pass

    def select_action(self, observation: Any) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


def test_camera_factors_move_agentview(scene) -> None:
    """camera_yaw turns the agentview camera about the table point it looks at: the image
    changes, the distance to that point does not, and 0 leaves LIBERO's camera as it was."""
    turned = load_scene(
        "libero",
        suite="libero_spatial",
        task_id=0,
        cameras=("agentview",),
        image_size=64,
        camera_yaw=15.0,
    )
    try:
        base_obs = scene.reset(FREE, seed=3)
        turned_obs = turned.reset(FREE, seed=3)
        key = "observation.images.agentview"
        assert np.abs(base_obs[key].astype(int) - turned_obs[key]).mean() > 1.0
        cam0, cam1 = scene._model.camera("agentview").id, turned._model.camera("agentview").id
        top = scene._table_top
        p0, p1 = scene._model.cam_pos[cam0], turned._model.cam_pos[cam1]
        assert p1[2] == pytest.approx(p0[2])  # yaw keeps the height
        assert turned.camera_pose == (15.0, 0.0, 1.0)
        assert scene.camera_pose == (0.0, 0.0, 1.0)
        assert top == pytest.approx(turned._table_top)
    finally:
        turned.close()
    with pytest.raises(PbsInputError, match="camera_yaw"):
        load_scene("libero", suite="libero_spatial", task_id=0, cameras=(), camera_yaw=120)
