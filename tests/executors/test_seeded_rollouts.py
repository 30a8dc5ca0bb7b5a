"""The rollout seed reaches the policy: ``reset(seed=...)`` / ``reset_slot(slot, seed)`` where
the policy takes one, the global generators seeded per rollout at B = 1, and the same outcomes
rollout by rollout for sampling policies whatever the process, the order, B or the executor.

The policies and the scene are the ``synthetic_*`` doubles of ``synthetic_sampling``.
"""

from __future__ import annotations

import json
import random
import sys
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.run.rollout import RolloutJob, run_rollouts

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from synthetic_sampling import (  # noqa: E402
    synthetic_BatchedSeededPolicy,
    synthetic_DriftScene,
    synthetic_GlobalPolicy,
    synthetic_SeededPolicy,
)

JOBS = [RolloutJob((0.1 + 0.1 * i, 0.5), 1000 + i) for i in range(8)]


def _states(results: list) -> list[tuple]:  # type: ignore[type-arg]
    return [(r.seed, r.failed, r.steps, r.error) for r in results]


def test_reset_gets_the_rollout_seed_where_it_takes_one() -> None:
    seen: list[object] = []

    class SyntheticSeedLog:
        def reset(self, seed: int | None = None) -> None:
            seen.append(seed)

        def select_action(self, observation: dict) -> np.ndarray:  # type: ignore[type-arg]
            return np.zeros(1)

    class SyntheticNoSeed(SyntheticSeedLog):
        def reset(self) -> None:  # type: ignore[override]
            seen.append("no seed")

    class SyntheticSlots:
        def reset_slot(self, slot: int, seed: int | None = None) -> None:
            seen.append((slot, seed))

        def select_actions(self, observations: dict) -> dict:  # type: ignore[type-arg]
            return {slot: np.zeros(1) for slot in observations}

    run_rollouts([synthetic_DriftScene()], SyntheticSeedLog(), JOBS[:2])
    run_rollouts([synthetic_DriftScene()], SyntheticNoSeed(), JOBS[:1])
    run_rollouts([synthetic_DriftScene(), synthetic_DriftScene()], SyntheticSlots(), JOBS[:2])
    assert seen == [1000, 1001, "no seed", (0, 1000), (1, 1001)]


def test_a_seeded_policy_gives_the_same_outcomes_in_any_order_and_any_b() -> None:
    one = _states(run_rollouts([synthetic_DriftScene()], synthetic_SeededPolicy(), JOBS))
    assert len({failed for _, failed, _, _ in one}) == 2  # the draws decide: some fail
    backwards = run_rollouts([synthetic_DriftScene()], synthetic_SeededPolicy(), JOBS[::-1])
    assert _states(backwards)[::-1] == one
    scenes = [synthetic_DriftScene() for _ in range(3)]
    batched = run_rollouts(scenes, synthetic_BatchedSeededPolicy(), JOBS[::-1])
    assert _states(batched)[::-1] == one


def test_at_b1_the_global_generators_are_seeded_per_rollout() -> None:
    pytest.importorskip("torch")
    scene, policy = synthetic_DriftScene(), synthetic_GlobalPolicy()
    first = _states(run_rollouts([scene], policy, JOBS))
    random.random(), np.random.random()  # noqa: NPY002 - what ran before must not matter
    again = _states(run_rollouts([scene], policy, JOBS[::-1]))[::-1]
    assert again == first and len({failed for _, failed, _, _ in first}) == 2


RUN_TEST = """
from functools import partial

import pytest

from synthetic_sampling import (
    synthetic_BatchedSeededPolicy, synthetic_DriftScene, synthetic_GlobalPolicy,
    synthetic_SeededPolicy,
)

MARK = pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=3, k=4)


@MARK
def test_seeded(pbs_cell):
    pbs_cell.run(scene=synthetic_DriftScene, policy=synthetic_SeededPolicy)


@MARK
def test_batched(pbs_cell):
    pbs_cell.run(scene=synthetic_DriftScene, policy=synthetic_BatchedSeededPolicy)


@MARK
def test_global(pbs_cell):
    pbs_cell.run(scene=synthetic_DriftScene, policy=synthetic_GlobalPolicy, batch=1)
"""


def _logs(directory: Path) -> dict[str, list[tuple]]:  # type: ignore[type-arg]
    logs = {}
    for path in sorted(directory.glob("*.rollouts.jsonl")):
        rows = [json.loads(line) for line in path.read_text().splitlines()[1:]]
        logs[path.name.split("__")[1].split(".")[0]] = sorted(
            (r["cell"][0], r["cell"][1], r["k"], r["seed"], r["failed"], r["steps"]) for r in rows
        )
    return logs


@pytest.mark.slow
def test_sampling_policies_give_the_same_outcomes_across_n_batch_and_ray(
    pytester: pytest.Pytester, ray_env: Path
) -> None:
    pytest.importorskip("ray")
    pytest.importorskip("torch")
    pytester.makepyfile(synthetic_sampling=(HERE / "synthetic_sampling.py").read_text())
    pytester.makepyfile(test_sampling=RUN_TEST)
    runs = {
        "n0-b1": ["-n", "0", "--pbs-batch=1"],
        "n2-b1": ["-n", "2", "--pbs-batch=1"],
        "n0-b3": ["-n", "0", "--pbs-batch=3"],
        "ray-b1": ["-p", "no:xdist", "--pbs-executor=ray", "--pbs-batch=1"],
        "ray-b3": ["-p", "no:xdist", "--pbs-executor=ray", "--pbs-batch=3"],
    }
    logs = {}
    for name, args in runs.items():
        out = pytester.path / f"rep-{name}"
        result = pytester.runpytest_subprocess(
            *args, "-p", "no:randomly", "--pbs-seed=5", f"--pbs-report={out}",
            "--pbs-ray-address=local", "--pbs-ray-cpus=1", "--pbs-ray-actors=2",
        )  # fmt: skip
        result.assert_outcomes(passed=27)
        logs[name] = _logs(out)
    reference = logs["n0-b1"]
    assert sorted(reference) == ["test_batched", "test_global", "test_seeded"]
    assert all(len(log) == 36 for log in reference.values())
    assert len({r[4] for r in reference["test_seeded"]}) == 2  # the draws decide outcomes
    for name, log in logs.items():
        assert log == reference, f"outcomes of {name} differ from -n 0 --pbs-batch=1"
