"""``pbs_cell.run``: the plugin runs the cell's rollouts from factories, in lockstep batches.

Through pytester with xdist absent, ``-n 0`` and ``-n 2``. The scene and policies are test
doubles (``synthetic_*``): a one-number "reach" task whose episode length and outcome come
only from the rollout's seed and the distractor position, so no simulator is needed.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

SYNTHETIC = '''
import os
from functools import partial

import numpy as np
import pytest

from pytest_pbs.core.workspace import Workspace

BUILT = {"scene": 0, "policy": 0}


class SyntheticScene:
    """Test double: the episode lasts 3..11 steps (from the seed); it fails more often with
    the distractor in the lower-left quarter, never when the distractor is removed."""

    name = "synthetic"
    instruction = "reach"
    horizon = 20
    camera_names = ()
    action_dim = 1
    control_hz = 10.0
    workspace = Workspace(0.0, 1.0, 0.0, 1.0)

    def __init__(self, tag="a"):
        BUILT["scene"] += 1
        self.tag = tag
        self.pid = os.getpid()

    def reset(self, xy, seed):
        rng = np.random.default_rng(seed)
        self.length = int(rng.integers(3, 12))
        self.unlucky = rng.random()
        self.xy, self.t = xy, 0
        return {"observation.state": np.array([0.0], dtype=np.float32), "task": "reach"}

    def step(self, action):
        self.t += 1
        obs = {"observation.state": np.array([float(self.t)], dtype=np.float32), "task": "reach"}
        return obs, self.t >= self.length

    def success(self):
        if self.xy is None:
            return True
        blind = self.xy[0] < 0.5 and self.xy[1] < 0.5
        return self.unlucky > (0.8 if blind else 0.1)

    def is_feasible(self, x, y):
        return True

    def top_view(self, size=512):
        return np.zeros((size, size, 3), dtype=np.uint8)

    def top_view_extent(self):
        return (0.0, 1.0, 0.0, 1.0)


class SyntheticBatchedPolicy:
    """Test double: answers every slot at once; counts its calls."""

    def __init__(self):
        BUILT["policy"] += 1
        self.calls = 0

    def reset_slot(self, slot):
        pass

    def select_actions(self, observations):
        self.calls += 1
        return {slot: np.array([1.0]) for slot in observations}


class SyntheticPlainPolicy:
    """Test double: a one-episode policy (reset / select_action)."""

    def __init__(self):
        BUILT["policy"] += 1

    def reset(self):
        pass

    def select_action(self, observation):
        return np.array([1.0])


SCENE = partial(SyntheticScene, "a")
'''

RUN_TEST = """
from functools import partial

import pytest

from synthetic_run import BUILT, SCENE, SyntheticBatchedPolicy, SyntheticPlainPolicy, SyntheticScene


@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=3, k=6{marker_extra})
def test_batched(pbs_cell):
    results = pbs_cell.run(scene=SCENE, policy=SyntheticBatchedPolicy)
    assert len(results) == len(pbs_cell.records) == 6
    # a fresh partial per call still finds the same scenes: equal factories share
    assert BUILT["scene"] <= pbs_cell.settings.batch and BUILT["policy"] <= 2


@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=3, k=6{marker_extra})
def test_plain(pbs_cell):
    pbs_cell.run(scene=partial(SyntheticScene, "a"), policy=SyntheticPlainPolicy)
    # the second test reuses the first's scenes; the plain policy is made once per slot
    assert BUILT["scene"] <= pbs_cell.settings.batch
    assert BUILT["policy"] <= 1 + pbs_cell.settings.batch
"""

MODES = {
    "no-xdist": ["-p", "no:xdist"],
    "n0": ["-n", "0"],
    "n2": ["-n", "2"],
}


def _rollouts(directory: Path) -> dict[str, list[tuple]]:  # type: ignore[type-arg]
    logs = {}
    for path in sorted(directory.glob("*.rollouts.jsonl")):
        rows = [json.loads(line) for line in path.read_text().splitlines()[1:]]
        logs[path.name] = sorted(
            (r["cell"][0], r["cell"][1], r["k"], r["x"], r["y"], r["seed"], r["failed"], r["steps"])
            for r in rows
        )
    return logs


def _write(pytester: pytest.Pytester, marker_extra: str = "") -> None:
    pytester.makepyfile(synthetic_run=SYNTHETIC)
    pytester.makepyfile(test_run=RUN_TEST.replace("{marker_extra}", marker_extra))


def test_outcomes_are_identical_for_every_batch_size_and_mode(pytester: pytest.Pytester) -> None:
    _write(pytester)
    logs = {}
    for batch in (1, 4):
        for mode, args in MODES.items():
            out = pytester.path / f"rep-{mode}-b{batch}"
            result = pytester.runpytest_subprocess(
                *args, f"--pbs-batch={batch}", "--pbs-seed=5", f"--pbs-report={out}"
            )
            result.assert_outcomes(passed=18)
            logs[(mode, batch)] = _rollouts(out)
    first = logs[("no-xdist", 1)]
    assert len(first) == 2 and all(len(rows) == 54 for rows in first.values())
    assert all(log == first for log in logs.values()), "outcomes depend on B or on -n"
    steps = {row[7] for rows in first.values() for row in rows}
    assert len(steps) > 3, "episode lengths must differ, so that slots free at different times"


def test_marker_batch_and_ini_are_read(pytester: pytest.Pytester) -> None:
    _write(pytester, marker_extra=", batch=3")
    pytester.makeini("[pytest]\npbs_batch = 2\n")
    pytester.makeconftest(
        "def pytest_runtest_call(item):\n"
        "    cell = item.funcargs['pbs_cell']\n"
        "    print('BATCH', item.name, cell.settings.batch)\n"
    )
    result = pytester.runpytest_subprocess("-p", "no:xdist", "-s", "-k", "r0c0")
    result.stdout.fnmatch_lines(["*BATCH test_batched?r0c0? 3*"])
    result = pytester.runpytest_subprocess("-p", "no:xdist", "-s", "-k", "r0c0", "--pbs-batch=0")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*--pbs-batch*"])


def test_an_unpicklable_factory_is_refused_naming_the_cell(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(synthetic_run=SYNTHETIC)
    pytester.makepyfile(
        test_bad="""
import pytest
from synthetic_run import SyntheticBatchedPolicy, SyntheticScene

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=1, k=2)
def test_lambda(pbs_cell):
    pbs_cell.run(scene=lambda: SyntheticScene(), policy=SyntheticBatchedPolicy)
"""
    )
    result = pytester.runpytest_subprocess("-p", "no:xdist")
    result.stdout.fnmatch_lines(["*pbs_cell.run() in *test_lambda[[]r0c0[]]*cannot be pickled*"])


@pytest.mark.parametrize("mode", ["no-xdist", "n2"])
def test_control_items_run_without_the_distractor(pytester: pytest.Pytester, mode: str) -> None:
    _write(pytester)
    out = pytester.path / "rep"
    result = pytester.runpytest_subprocess(
        *MODES[mode], "--pbs-control", "--pbs-seed=5", f"--pbs-report={out}", "-k", "batched"
    )
    result.assert_outcomes(passed=18)
    (path,) = out.glob("*.report.json")
    control = json.loads(path.read_text())["control"]
    # the synthetic scene never fails without its distractor: run() removed it
    assert control["n_rollouts"] == 54 and control["failures"] == 0


class SyntheticSeededScene:
    """Test double: fails from the seed alone, or when the distractor is in the left half."""

    name = "synthetic-seeded"
    instruction = "reach"
    horizon = 5
    camera_names = ()
    action_dim = 1
    control_hz = 10.0

    def reset(self, xy, seed):  # type: ignore[no-untyped-def]
        import numpy as np

        self.xy, self.seed, self.t = xy, seed, 0
        return {"observation.state": np.zeros(1, dtype=np.float32)}

    def step(self, action):  # type: ignore[no-untyped-def]
        import numpy as np

        self.t += 1
        return {"observation.state": np.zeros(1, dtype=np.float32)}, self.t >= 2 + self.seed % 3

    def success(self) -> bool:
        blocked = self.xy is not None and self.xy[0] < 0.5
        return not blocked and self.seed % 4 != 0


class SyntheticIdle:
    """Test double: a plain policy that always answers 0."""

    def reset(self) -> None:
        pass

    def select_action(self, observation):  # type: ignore[no-untyped-def]
        import numpy as np

        return np.zeros(1)


def _arms(loop_ignoring_the_flag: bool) -> tuple[dict, dict]:  # type: ignore[type-arg]
    from pytest_pbs.core.workspace import Workspace
    from pytest_pbs.options import PbsSettings
    from pytest_pbs.run.cell import PbsCell
    from pytest_pbs.run.rollout import run_rollout

    settings = PbsSettings(workspace=Workspace(0.0, 1.0, 0.0, 1.0), grid=2, k=4, seed=1)
    arms: dict[str, dict] = {"distractor": {}, "control": {}}  # type: ignore[type-arg]
    for arm in arms:
        for row in range(2):
            for col in range(2):
                cell = PbsCell(row, col, settings, "test_x", arm)
                if loop_ignoring_the_flag:  # issue: the control arm never reads the flag
                    scene = SyntheticSeededScene()
                    for position in cell.positions:
                        result = run_rollout(scene, SyntheticIdle(), position)
                        cell.record(position, failed=result.failed, steps=result.steps)
                else:
                    cell.run(scene=SyntheticSeededScene, policy=SyntheticIdle)
                arms[arm][(row, col)] = cell.payload()
    return arms["distractor"], arms["control"]


def test_a_control_arm_copying_the_treatment_is_warned_about() -> None:
    from pytest_pbs.run.cell import control_ignored_warning

    treatment, control = _arms(loop_ignoring_the_flag=True)
    warning = control_ignored_warning("test_x", treatment, control)
    assert warning is not None
    assert "test_x" in warning and "16 rollouts" in warning and "distractor_present" in warning
    treatment, control = _arms(loop_ignoring_the_flag=False)
    assert control_ignored_warning("test_x", treatment, control) is None
    # run() removed the distractor: the left half fails only in the distractor arm
    left = [r for (row, col), p in treatment.items() if col == 0 for r in p["records"]]
    left_control = [r for (row, col), p in control.items() if col == 0 for r in p["records"]]
    assert all(r["failed"] for r in left) and not all(r["failed"] for r in left_control)
    assert control_ignored_warning("test_x", treatment, {}) is None
