"""The rollout runner's own cost: ``run_rollouts`` on a scene and a policy that cost nothing.

A ``synthetic_*`` scene (20 steps, no physics, no images) and policy (a zero action) leave only
the runner: resets, the lockstep loop, the deadline checks, the per-rollout seeding of the
global generators at B = 1 and the results. Printed: microseconds of CPU per control step and
per rollout at B = 1 (a plain policy, one slot) and B = 8 (a batched policy), the median of
``--repeats`` blocks. Compare two checkouts by running it with each on ``PYTHONPATH``::

    PYTHONPATH=. python benchmarks/runner_overhead.py [--rollouts 400] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from pytest_pbs.run.rollout import RolloutJob, run_rollouts

STEPS = 20


class synthetic_FreeScene:
    """Test double: ``STEPS`` steps of nothing."""

    horizon = STEPS

    def reset(self, xy: Any, seed: int) -> dict[str, Any]:
        self.t = 0
        return {"observation.state": np.zeros(2, dtype=np.float32)}

    def step(self, action: Any) -> tuple[dict[str, Any], bool]:
        self.t += 1
        return {"observation.state": np.zeros(2, dtype=np.float32)}, self.t >= STEPS

    def success(self) -> bool:
        return True


class synthetic_ZeroPolicy:
    """Test double: a zero action."""

    def reset(self) -> None:
        pass

    def select_action(self, observation: Any) -> np.ndarray:
        return np.zeros(2)


class synthetic_ZeroBatched:
    """Test double: a zero action for every slot, in one call."""

    def reset_slot(self, slot: int) -> None:
        pass

    def select_actions(self, observations: dict[int, Any]) -> dict[int, np.ndarray]:
        return {slot: np.zeros(2) for slot in observations}


def block_us(batch: int, rollouts: int) -> float:
    """CPU microseconds per rollout of one block of ``rollouts`` rollouts."""
    scenes = [synthetic_FreeScene() for _ in range(batch)]
    policy = synthetic_ZeroPolicy() if batch == 1 else synthetic_ZeroBatched()
    jobs = [RolloutJob((0.5, 0.5), seed) for seed in range(rollouts)]
    started = time.process_time()
    results = run_rollouts(scenes, policy, jobs)  # type: ignore[arg-type]
    elapsed = time.process_time() - started
    assert len(results) == rollouts and all(r.steps == STEPS for r in results)
    return elapsed / rollouts * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=400)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    for batch in (1, 8):
        block_us(batch, 20)  # warm up
        per_rollout = statistics.median(block_us(batch, args.rollouts) for _ in range(args.repeats))
        print(
            f"B = {batch}: {per_rollout:7.1f} us CPU per rollout, "
            f"{per_rollout / STEPS:6.2f} us per control step ({STEPS} steps)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
