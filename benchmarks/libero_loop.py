"""Our LIBERO loop against LIBERO's own ``OffScreenRenderEnv`` loop, on the same steps and images.

Run from the LIBERO venv: ``PYTHONPATH=. .venv-libero/bin/python benchmarks/libero_loop.py
[--repeats 3] [--steps 120]``

One action sequence (the scripted expert's from one distractor position and seed, recorded
once) is replayed, with the policy's own time taken out, through:

``libero``
    LIBERO's own evaluation loop: ``env.reset()``, ``env.set_init_state(...)``, the distractor
    moved, 10 no-op steps, then ``env.step(action)`` per action; every frame rendered. numpy's
    global generator is seeded and the gripper's command cleared as the scene does, so the two
    loops start from the same state.
``ours-every-frame``
    :func:`pytest_pbs.run.rollout.run_rollouts` on :class:`~pytest_pbs.sim.libero.LiberoScene`
    with a replay policy that reads every observation: every frame is drawn too. The ratio to
    ``libero`` is the plugin's overhead (target: at most 1.10).
``ours``
    The same with a replay policy that reads one observation in 10, as the bundled ACT policy
    does (chunks of 10): the frames nobody reads are not drawn.

Repeats are interleaved; each line gives the median wall and CPU time per step and the ratio to
``libero``. Before timing, the script checks that the frames our loop hands the policy equal
LIBERO's (turned upright) and that both loops end in the same state.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Mapping
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from pytest_pbs.run.rollout import RolloutJob, run_rollouts
from pytest_pbs.sim import load_scene
from pytest_pbs.sim.libero import ensure_libero_config
from pytest_pbs.sim.libero.scene import DUMMY_ACTION, RESET_TRIES
from pytest_pbs.sim.robosuite_base import reset_grippers, reset_with_retries, seeded_global_rng

#: The plugin's overhead over LIBERO's own loop that the loop aims below (a ratio).
TARGET = 1.10
#: Where the distractor stands and the seed (a free spot of libero_spatial task 0).
POSITION, SEED = (0.10, 0.40), 7
CAMERA = "agentview"


class ReplayPolicy:
    """A batched stand-in that replays ``actions`` and reads one observation in ``period``."""

    def __init__(self, actions: np.ndarray, period: int) -> None:
        self.actions, self.period = actions, period
        self.t = 0
        self.read: list[np.ndarray] = []

    def reset_slot(self, slot: int) -> None:
        self.t = 0
        self.read = []

    def reads_next_observation(self, slot: int) -> bool:
        return self.t % self.period == 0

    def select_actions(self, observations: Mapping[int, Any]) -> dict[int, np.ndarray]:
        (obs,) = observations.values()
        if self.t % self.period == 0:
            self.read.append(obs[f"observation.images.{CAMERA}"])
        action = self.actions[min(self.t, len(self.actions) - 1)]
        self.t += 1
        return dict.fromkeys(observations, action)


def record_actions(scene: Any, steps: int) -> np.ndarray:
    """The expert's actions from :data:`POSITION`, up to ``steps`` or its success."""
    obs = scene.reset(POSITION, SEED)
    expert = scene.expert()
    actions = []
    for _ in range(steps):
        action = expert.select_action(obs)
        actions.append(action)
        obs, done = scene.step(action)
        if done:
            break
    return np.array(actions)


def libero_loop(scene: Any, actions: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """LIBERO's own loop on the scene's ``OffScreenRenderEnv``; its frames (upright) and the
    final qpos/qvel."""
    env, inner = scene.env, scene.env.env
    with seeded_global_rng(scene.layout_seed):
        reset_with_retries(inner, RESET_TRIES)
        reset_grippers(inner)
        env.set_init_state(scene.init_states[scene.init_state])
    data = inner.sim.data._data
    adr, dof = scene._qpos_adr, scene._dof_adr
    quat = np.asarray(data.qpos[adr + 3 : adr + 7]).copy()
    z = scene._table_top + scene._rest_height + 0.005
    data.qpos[adr : adr + 7] = [*POSITION, z, *quat]
    data.qvel[dof : dof + 6] = 0.0
    inner.sim.forward()
    for _ in range(scene.settle_steps):
        obs, *_ = env.step(DUMMY_ACTION)
    frames = [obs[f"{CAMERA}_image"][::-1]]
    for action in actions:
        obs, *_ = env.step(action)
        frames.append(obs[f"{CAMERA}_image"][::-1])
    return frames, np.concatenate([data.qpos, data.qvel])


def ours(scene: Any, actions: np.ndarray, period: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Our loop; the frames the replay policy read and the final qpos/qvel."""
    policy = ReplayPolicy(actions, period)
    (result,) = run_rollouts([scene], policy, [RolloutJob(POSITION, SEED)], len(actions))
    assert result.error is None, result.error
    return policy.read, scene.physics_state()


def check_same(scene: Any, actions: np.ndarray) -> None:
    """Our frames are LIBERO's, and both loops end in the same state."""
    theirs, final = libero_loop(scene, actions)
    for period in (1, 10):
        read, mine = ours(scene, actions, period)
        # the frame read at step t is the observation before action t
        for t, frame in zip(range(0, len(actions), period), read, strict=False):
            np.testing.assert_array_equal(frame, theirs[t], err_msg=f"period {period} step {t}")
        np.testing.assert_array_equal(mine, final, err_msg=f"period {period}: final state")


def timed(run: Any) -> tuple[float, float]:
    """Wall and CPU seconds of ``run()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    run()
    return time.perf_counter() - wall, time.process_time() - cpu


def main(argv: list[str] | None = None) -> int:
    """Print the loops' times per step side by side; 0 when the target was met."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--image-size", type=int, default=64)
    args = parser.parse_args(argv)
    ensure_libero_config()
    scene = load_scene("libero", cameras=(CAMERA,), image_size=args.image_size)
    try:
        actions = record_actions(scene, args.steps)
        check_same(scene, actions)
        print(f"frames and final states identical ({len(actions)} steps)", flush=True)
        loops = {
            "libero": lambda: libero_loop(scene, actions),
            "ours-every-frame": lambda: ours(scene, actions, 1),
            "ours": lambda: ours(scene, actions, 10),
        }
        times: dict[str, list[tuple[float, float]]] = {name: [] for name in loops}
        for _ in range(args.repeats):
            for name, run in loops.items():
                times[name].append(timed(run))
    finally:
        scene.close()
    steps = len(actions) + scene.settle_steps
    base_wall = statistics.median(w for w, _ in times["libero"])
    base_cpu = statistics.median(c for _, c in times["libero"])
    header = ("loop", "wall ms/step", "CPU ms/step", "wall ratio", "CPU ratio")
    print("{:18s} {:>13s} {:>12s} {:>10s} {:>9s}".format(*header))
    for name, pairs in times.items():
        wall = statistics.median(w for w, _ in pairs)
        cpu = statistics.median(c for _, c in pairs)
        print(
            f"{name:18s} {1000 * wall / steps:13.1f} {1000 * cpu / steps:12.1f} "
            f"{wall / base_wall:10.3f} {cpu / base_cpu:9.3f}"
        )
    overhead = statistics.median(c for _, c in times["ours-every-frame"]) / base_cpu
    met = overhead <= TARGET
    verdict = "met" if met else "MISSED"
    print(
        f"plugin overhead (CPU, every frame drawn): {overhead:.3f} (target <= {TARGET}): {verdict}"
    )
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
