"""The native tabletop scene: interface, determinism, placement, feasibility, expert."""

from __future__ import annotations

import numpy as np
import pytest

from pytest_pbs.core.seeding import sample_position
from pytest_pbs.core.workspace import Grid
from pytest_pbs.errors import PbsInputError
from pytest_pbs.run.rollout import run_rollout
from pytest_pbs.sim import PlacementRejected, Scene, load_scene
from pytest_pbs.sim.tabletop import TabletopLayout, TabletopScene

pytestmark = pytest.mark.sim

#: Distractor placements far from the target, the bowl and the gripper's path.
CLEAN_SPOTS = [(0.15, 0.22), (0.15, -0.24), (-0.22, -0.22), (-0.22, 0.22), (0.17, 0.0)]


def _drive(scene, policy, xy, seed: int, steps: int) -> np.ndarray:
    obs = scene.reset(xy, seed)
    policy.reset()
    for _ in range(steps):
        obs, _done = scene.step(policy.select_action(obs))
    return scene.physics_state()


def test_scene_satisfies_protocol(tabletop) -> None:
    assert isinstance(tabletop, Scene)
    assert tabletop.instruction == "put the red cube in the bowl"
    obs = tabletop.reset((0.15, 0.2), seed=3)
    state = obs["observation.state"]
    assert state.dtype == np.float32 and state.shape == (4,)
    image = obs["observation.images.front"]
    assert image.dtype == np.uint8 and image.shape == (84, 84, 3)
    assert obs["task"] == tabletop.instruction
    obs, done = tabletop.step(np.array([*state[:3], -1.0]))
    assert not done
    assert set(obs) == {"observation.state", "observation.images.front", "task"}


def test_a_step_without_images_is_the_same_physics(tabletop) -> None:
    drawn = load_scene("tabletop", image_size=32)
    try:
        expert_a, expert_b = tabletop.expert(), drawn.expert()
        obs_a = tabletop.reset((0.15, 0.2), seed=5)
        obs_b = drawn.reset((0.15, 0.2), seed=5)
        expert_a.reset()
        expert_b.reset()
        before = drawn.render_time_total
        for _ in range(40):
            obs_a, done_a = tabletop.step_without_images(expert_a.select_action(obs_a))
            obs_b, done_b = drawn.step(expert_b.select_action(obs_b))
            assert done_a == done_b
            np.testing.assert_array_equal(tabletop.physics_state(), drawn.physics_state())
            np.testing.assert_array_equal(obs_a["observation.state"], obs_b["observation.state"])
        assert set(obs_a) == {"observation.state", "task"}
        assert "observation.images.front" in obs_b and drawn.render_time_total > before
    finally:
        drawn.close()


def test_unknown_scene_names_the_valid_ones() -> None:
    with pytest.raises(PbsInputError, match="tabletop"):
        load_scene("nope")


def test_same_seed_same_state_twice(tabletop) -> None:
    expert = tabletop.expert()
    first = _drive(tabletop, expert, (0.12, 0.05), seed=11, steps=30)
    second = _drive(tabletop, expert, (0.12, 0.05), seed=11, steps=30)
    np.testing.assert_array_equal(first, second)
    other = _drive(tabletop, expert, (0.12, 0.05), seed=12, steps=30)
    assert not np.array_equal(first, other)


def test_two_scene_instances_agree() -> None:
    pytest.importorskip("mujoco")  # after pytest_pbs.sim: MUJOCO_GL set
    a, b = load_scene("tabletop"), load_scene("tabletop")
    try:
        sa = _drive(a, a.expert(), (-0.1, 0.2), seed=5, steps=25)
        sb = _drive(b, b.expert(), (-0.1, 0.2), seed=5, steps=25)
        np.testing.assert_array_equal(sa, sb)
    finally:
        a.close()
        b.close()


def test_feasibility_excludes_fixtures(tabletop) -> None:
    lay = tabletop.layout
    assert not tabletop.is_feasible(*lay.bowl_xy)
    assert not tabletop.is_feasible(9.0, 9.0)
    assert not tabletop.is_feasible(float("nan"), 0.0)
    assert not tabletop.is_feasible(*lay.base_xy)
    # on the target's usual spot is allowed (the cube is drawn elsewhere in its square):
    # that is where a look-alike makes a policy blind
    assert tabletop.is_feasible(*lay.target_xy)
    assert tabletop.is_feasible(lay.target_xy[0] + 0.07, lay.target_xy[1])
    assert tabletop.is_feasible(0.1, 0.0)
    # deterministic
    assert [tabletop.is_feasible(0.1, 0.0) for _ in range(3)] == [True] * 3


def test_placement_that_leaves_the_target_no_room_is_infeasible() -> None:
    # with a jitter smaller than a cube, the target's whole square is covered near its centre
    scene = TabletopScene(cameras=(), layout=TabletopLayout(target_jitter=0.01))
    try:
        tx, ty = scene.layout.target_xy
        assert not scene.is_feasible(tx, ty)
        assert not scene.is_feasible(tx + 0.03, ty)
        assert scene.is_feasible(tx + 0.07, ty)
    finally:
        scene.close()


def test_reset_draws_the_target_clear_of_the_distractor(tabletop) -> None:
    lay = tabletop.layout
    reach = 2 * lay.cube_half
    for seed in range(30):
        tabletop.reset(lay.target_xy, seed)
        target = tabletop.target_position()
        distractor = tabletop.distractor_position()
        assert distractor is not None
        assert max(abs(target[0] - distractor[0]), abs(target[1] - distractor[1])) >= reach
        assert abs(target[0] - lay.target_xy[0]) <= lay.target_jitter + 1e-9
        assert abs(target[1] - lay.target_xy[1]) <= lay.target_jitter + 1e-9


def test_distractor_away_from_the_target_leaves_every_draw_as_it_was(tabletop) -> None:
    # the same seed gives the same target, bowl and start with the distractor far or removed
    for seed in range(5):
        tabletop.reset((-0.2, 0.2), seed)
        far = (tabletop.target_position(), tabletop.bowl_position(), tabletop.physics_state())
        tabletop.reset(None, seed)
        removed = (tabletop.target_position(), tabletop.bowl_position())
        np.testing.assert_allclose(far[0], removed[0], atol=1e-6)
        np.testing.assert_array_equal(far[1], removed[1])


def test_placement_stays_in_its_cell(tabletop) -> None:
    grid = Grid(tabletop.workspace, 7)
    for row, col in [(0, 0), (3, 4), (6, 6), (2, 3), (5, 1)]:
        for k in range(2):
            pos = sample_position(grid, row, col, k, run_seed=1, feasible=tabletop.is_feasible)
            if pos is None:
                continue
            tabletop.reset((pos.x, pos.y), pos.seed)
            settled = tabletop.distractor_position()
            assert settled is not None
            assert grid.cell_of(settled[0], settled[1]) == (row, col)
            assert abs(settled[0] - pos.x) < 0.003 and abs(settled[1] - pos.y) < 0.003
            assert abs(settled[2] - 0.02) < 0.003


def test_only_cells_under_the_bowl_are_infeasible_on_default_grid(tabletop) -> None:
    grid = Grid(tabletop.workspace, 7)
    missing = [
        cell
        for cell in grid.cells()
        if sample_position(grid, *cell, 0, run_seed=0, feasible=tabletop.is_feasible) is None
    ]
    bx, by = tabletop.layout.bowl_xy
    assert len(missing) <= 2
    for cell in missing:
        x0, x1, y0, y1 = grid.cell_bounds(*cell)
        assert x0 > bx - 0.1 and x1 < bx + 0.1 and y0 > by - 0.1 and y1 < by + 0.1


def test_placement_without_room_for_the_target_is_rejected() -> None:
    scene = TabletopScene(cameras=(), layout=TabletopLayout(target_jitter=0.01))
    try:
        with pytest.raises(PlacementRejected, match="no place for the target"):
            scene.reset(scene.layout.target_xy, seed=0)
    finally:
        scene.close()


def test_placement_that_does_not_settle_is_rejected(tabletop) -> None:
    # inside the robot's base column: the cube is pushed out while settling
    with pytest.raises(PlacementRejected, match="did not stay put"):
        tabletop.reset(tabletop.layout.base_xy, seed=0)


def test_removed_distractor(tabletop) -> None:
    obs = tabletop.reset(None, seed=1)
    assert tabletop.distractor_position() is None
    assert obs["observation.images.front"].shape == (84, 84, 3)
    result = run_rollout(tabletop, tabletop.expert(), None, seed=1)
    assert result.success and result.error is None


def test_top_view_and_pixel_mapping(tabletop) -> None:
    tabletop.reset((0.15, 0.2), seed=0)
    image = tabletop.top_view(256)
    assert image.shape == (256, 256, 3) and image.dtype == np.uint8
    xmin, xmax, ymin, ymax = tabletop.top_view_extent()
    assert tabletop.world_to_top_view_pixels(xmin, ymax, 256) == pytest.approx((0.0, 0.0))
    assert tabletop.world_to_top_view_pixels(xmax, ymin, 256) == pytest.approx((256.0, 256.0))
    # the orange distractor is where the mapping says it is (the table is dull brown)
    col, row = tabletop.world_to_top_view_pixels(0.15, 0.2, 256)
    r, g, b = image[int(row), int(col)].astype(int)
    assert r > 170 and r > g > b and b < 60


def test_wrist_camera_optional() -> None:
    pytest.importorskip("mujoco")  # after pytest_pbs.sim: MUJOCO_GL set
    scene = load_scene("tabletop", cameras=("front", "wrist"), image_size=96)
    try:
        obs = scene.reset((0.15, 0.2), seed=0)
        assert obs["observation.images.wrist"].shape == (96, 96, 3)
        assert obs["observation.images.front"].shape == (96, 96, 3)
    finally:
        scene.close()


def test_bad_action_is_an_error(tabletop) -> None:
    tabletop.reset((0.15, 0.2), seed=0)
    with pytest.raises(PbsInputError):
        tabletop.step(np.zeros(3))


def test_expert_succeeds_on_clean_placements_fast(tabletop) -> None:
    expert = tabletop.expert()
    results = [
        run_rollout(tabletop, expert, CLEAN_SPOTS[seed % len(CLEAN_SPOTS)], seed=seed)
        for seed in range(20)
    ]
    assert all(r.error is None for r in results), [r.error for r in results]
    assert sum(r.success for r in results) >= 19


@pytest.mark.slow
def test_expert_success_rate_200_seeds(tabletop) -> None:
    expert = tabletop.expert()
    rng = np.random.default_rng(0)
    results = []
    for seed in range(200):
        xy = CLEAN_SPOTS[int(rng.integers(len(CLEAN_SPOTS)))]
        results.append(run_rollout(tabletop, expert, xy, seed=1000 + seed))
    errors = [r.error for r in results if r.error]
    assert errors == []
    rate = sum(r.success for r in results) / len(results)
    assert rate >= 0.95, rate


@pytest.mark.slow
def test_expert_over_random_feasible_placements_is_recorded(tabletop) -> None:
    """Over the whole workspace the expert may fail where the distractor blocks it; no errors."""
    grid = Grid(tabletop.workspace, 7)
    expert = tabletop.expert()
    results = []
    for row, col in grid.cells():
        pos = sample_position(grid, row, col, 0, run_seed=7, feasible=tabletop.is_feasible)
        if pos is None:  # the cells under the bowl
            continue
        results.append(run_rollout(tabletop, expert, pos))
    assert all(r.error is None for r in results), [r.error for r in results]
    assert sum(r.success for r in results) >= 0.8 * len(results)
