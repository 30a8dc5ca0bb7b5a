"""Renderers sharing one GL context draw what ``mujoco.Renderer`` draws, frame for frame."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def _scenes(n: int) -> list[object]:
    from pytest_pbs.sim import load_scene

    # load_scene, not TabletopScene: it loads triton before the test's first GL context
    scenes = [load_scene("tabletop", cameras=()) for _ in range(n)]
    for i, scene in enumerate(scenes):
        scene.reset((-0.12 + 0.03 * i, 0.04 * (i % 3) - 0.04), seed=i)
    return scenes


def test_frames_are_byte_identical_to_mujoco_renderer_with_scenes_taking_turns() -> None:
    import mujoco

    from pytest_pbs.sim import rendering
    from pytest_pbs.sim.rendering import SharedContextRenderer

    scenes = _scenes(4)
    sizes = [(64, 64), (48, 80)]  # two image sizes: two shared contexts
    own = {(i, s): mujoco.Renderer(sc.model, *s) for i, sc in enumerate(scenes) for s in sizes}  # type: ignore[attr-defined]
    shared = {key: SharedContextRenderer(scenes[key[0]].model, *key[1]) for key in own}  # type: ignore[attr-defined]
    try:
        mine = [c for k, c in rendering._CONTEXTS.items() if k[0] == threading.get_ident()]
        assert len(mine) == 2
        # the four scenes' models are equal: one MjrContext per image size serves them all
        assert [len(c._mjr) for c in mine] == [1, 1]
        rng = np.random.default_rng(0)
        turns = [(i, sizes[j]) for i, j in [(3, 0), (0, 1), (2, 0), (1, 1), (0, 0), (3, 1)]]
        for _ in range(3):
            for i, size in turns:
                data = scenes[i].data  # type: ignore[attr-defined]
                for camera in ("front", "top"):
                    own[i, size].update_scene(data, camera=camera)
                    shared[i, size].update_scene(data, camera=camera)
                    expected, got = own[i, size].render(), shared[i, size].render()
                    assert got.shape == (*size, 3) and got.dtype == np.uint8
                    assert got.flags.c_contiguous
                    assert np.array_equal(got, expected), (i, size, camera)
            for scene in scenes:
                scene.step(np.array([*rng.uniform(-0.1, 0.1, 2), 0.2, -1.0]))  # type: ignore[attr-defined]
    finally:
        for renderer in [*own.values(), *shared.values()]:
            renderer.close()
        for scene in scenes:
            scene.close()  # type: ignore[attr-defined]
    # the last renderer of a size freed its context
    assert not [k for k in rendering._CONTEXTS if k[0] == threading.get_ident()]


def test_a_closed_renderer_refuses_to_render_and_an_oversized_image_is_refused() -> None:
    from pytest_pbs.sim.rendering import SharedContextRenderer

    (scene,) = _scenes(1)
    model = scene.model  # type: ignore[attr-defined]
    renderer = SharedContextRenderer(model, 32, 32)
    renderer.update_scene(scene.data, camera="front")  # type: ignore[attr-defined]
    assert renderer.render().shape == (32, 32, 3)
    renderer.close()
    renderer.close()  # twice is fine
    with pytest.raises(RuntimeError, match="after close"):
        renderer.render()
    too_wide = int(model.vis.global_.offwidth) + 1
    with pytest.raises(ValueError, match="offscreen buffer"):
        SharedContextRenderer(model, 32, too_wide)
    other = SharedContextRenderer(model, 32, 32)
    with pytest.raises(ValueError, match="does not exist"):
        other.update_scene(scene.data, camera="nope")  # type: ignore[attr-defined]
    other.close()
    scene.close()  # type: ignore[attr-defined]


def test_a_geom_buffer_too_small_for_a_frame_grows_and_the_frame_loses_no_geom(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mujoco

    from pytest_pbs.sim.rendering import MAX_GEOM, SharedContextRenderer, initial_max_geom

    monkeypatch.chdir(tmp_path)  # MuJoCo logs its full-buffer warning to MUJOCO_LOG.TXT here
    (scene,) = _scenes(1)
    model, data = scene.model, scene.data  # type: ignore[attr-defined]
    assert initial_max_geom(model) == 1000 < MAX_GEOM  # the tabletop: far from 1,000 geoms
    own = mujoco.Renderer(model, 48, 48)
    small = SharedContextRenderer(model, 48, 48, max_geom=2)  # fewer than one frame draws
    half = SharedContextRenderer(model, 48, 48, max_geom=2 * model.ngeom - 1)  # > half used
    try:
        for camera in ("front", "top"):
            own.update_scene(data, camera=camera)
            for renderer in (small, half):
                renderer.update_scene(data, camera=camera)
                assert renderer._scene.ngeom == own.scene.ngeom > 2
                assert 2 * renderer._scene.ngeom <= renderer._scene.maxgeom  # grown
                assert np.array_equal(renderer.render(), own.render()), camera
    finally:
        for renderer in (own, small, half):
            renderer.close()
        scene.close()  # type: ignore[attr-defined]
    # only the buffer that was full made MuJoCo warn
    assert (
        "visual geom buffer is full. Increase maxgeom above 2."
        in (tmp_path / "MUJOCO_LOG.TXT").read_text()
    )


def test_models_that_differ_get_their_own_mujoco_context_and_the_same_frames() -> None:
    import mujoco

    from pytest_pbs.sim import load_scene, rendering
    from pytest_pbs.sim.rendering import SharedContextRenderer, model_fingerprint

    plain, turned = (
        load_scene("tabletop", cameras=()),
        load_scene("tabletop", cameras=(), camera_yaw=20.0),
    )
    for scene in (plain, turned):
        scene.reset((-0.1, 0.0), seed=3)  # type: ignore[attr-defined]
    models = [plain.model, turned.model]  # type: ignore[attr-defined]
    assert model_fingerprint(models[0]) == model_fingerprint(
        load_scene("tabletop", cameras=()).model
    )  # type: ignore[attr-defined]
    assert model_fingerprint(models[0]) != model_fingerprint(models[1])
    own = [mujoco.Renderer(m, 40, 40) for m in models]
    shared = [SharedContextRenderer(m, 40, 40) for m in models]
    try:
        (context,) = [
            c for k, c in rendering._CONTEXTS.items() if k[:2] == (threading.get_ident(), 40)
        ]
        assert len(context._mjr) == 2
        for _ in range(2):  # taking turns between the two models' contexts
            for scene, mine, theirs in zip((plain, turned), shared, own, strict=True):
                mine.update_scene(scene.data, camera="front")  # type: ignore[attr-defined]
                theirs.update_scene(scene.data, camera="front")  # type: ignore[attr-defined]
                assert np.array_equal(mine.render(), theirs.render())
        shared[1].close()
        assert len(context._mjr) == 1  # the turned model's context went with its renderer
    finally:
        for renderer in [*own, *shared]:
            renderer.close()
        plain.close()  # type: ignore[attr-defined]
        turned.close()  # type: ignore[attr-defined]
