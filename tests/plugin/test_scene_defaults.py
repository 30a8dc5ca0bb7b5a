"""``pbs_cell.run`` holds the scene: a marker without ``workspace=`` / ``feasible=`` takes the
scene's own (an explicit marker argument still wins), and the report's top view is drawn from
a freshly reset scene, not from whatever the last rollout left."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.core.topview import TopView
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import PbsSettings, resolve_settings
from pytest_pbs.run.cell import PbsCell
from pytest_pbs.run.rollout import FactoryCache

SCENE_MODULE = '''
import numpy as np

from pytest_pbs.core.workspace import Workspace


class synthetic_HalfScene:
    """Test double: a workspace of its own whose left half (x < 0) is infeasible: a
    distractor put there is rejected at reset (an error outcome). Its top view shows its
    state: grey 100 after a reset without distractor, 200 with one."""

    name = "synthetic_half"
    instruction = "synthetic"
    horizon = 2
    workspace = Workspace(-1.0, 1.0, 0.0, 2.0)

    def __init__(self):
        self.shade = 0

    def is_feasible(self, x, y):
        return x >= 0.0

    def reset(self, xy, seed):
        if xy is not None and not self.is_feasible(*xy):
            from pytest_pbs.core.interfaces import PlacementRejected

            raise PlacementRejected(f"no room at {xy}")
        self.shade = 100 if xy is None else 200
        self.rng = np.random.default_rng(seed)
        return {"observation.state": np.zeros(1)}

    def step(self, action):
        return {"observation.state": np.zeros(1)}, True

    def success(self):
        return bool(self.rng.random() > 0.3)

    def top_view(self, size=512):
        return np.full((size, size, 3), self.shade, dtype=np.uint8)

    def top_view_extent(self):
        return (-1.0, 1.0, 0.0, 2.0)


class synthetic_Policy:
    def reset(self):
        pass

    def select_action(self, observation):
        return np.zeros(1)
'''

TEST_MODULE = """
import pytest

from synthetic_half import synthetic_HalfScene, synthetic_Policy


@pytest.mark.pbs(grid=2, k=5)
def test_scene_defaults(pbs_cell):
    pbs_cell.run(scene=synthetic_HalfScene, policy=synthetic_Policy)


@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=5)
def test_marker_workspace_wins(pbs_cell):
    pbs_cell.run(scene=synthetic_HalfScene, policy=synthetic_Policy)


@pytest.mark.pbs(feasible=lambda x, y: True, grid=2, k=5)
def test_marker_feasible_wins(pbs_cell):
    pbs_cell.run(scene=synthetic_HalfScene, policy=synthetic_Policy)
"""


def _reports(out: Path) -> dict[str, dict]:  # type: ignore[type-arg]
    return {
        p.name.split("__")[1].removesuffix(".report.json"): json.loads(p.read_text())
        for p in out.glob("*.report.json")
    }


@pytest.mark.parametrize("mode", [["-p", "no:xdist"], ["-n", "2"]])
def test_the_scenes_workspace_and_feasibility_by_default_and_the_marker_wins(
    pytester: pytest.Pytester, mode: list[str]
) -> None:
    pytester.makepyfile(synthetic_half=SCENE_MODULE, test_defaults=TEST_MODULE)
    out = pytester.path / "report"
    result = pytester.runpytest_subprocess(*mode, f"--pbs-report={out}", "--pbs-max-error-rate=1")
    result.assert_outcomes(passed=12)
    reports = _reports(out)
    defaults = reports["test_scene_defaults"]
    assert defaults["workspace"] == [-1.0, 1.0, 0.0, 2.0]
    assert defaults["n_errors"] == 0  # every draw feasible: the scene's is_feasible was used
    assert defaults["n_rollouts"] == 10  # the left column admits no placement
    assert reports["test_marker_workspace_wins"]["workspace"] == [0.0, 1.0, 0.0, 1.0]
    wins = reports["test_marker_feasible_wins"]
    assert wins["workspace"] == [-1.0, 1.0, 0.0, 2.0] and wins["n_errors"] == 10


def test_a_record_loop_without_workspace_says_what_to_give(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        """
        import pytest

        @pytest.mark.pbs(grid=2, k=2)
        def test_loop(pbs_cell):
            for position in pbs_cell.positions:
                pbs_cell.record(position, failed=False)
        """
    )
    result = pytester.runpytest_subprocess("-p", "no:xdist")
    result.stdout.fnmatch_lines(["*the pbs marker gives no workspace=*must give workspace=*"])
    assert result.ret != 0


def test_a_staged_strategy_without_workspace_is_refused_at_collection() -> None:
    with pytest.raises(PbsInputError, match=r"strategy 'refine'.*plans its positions"):
        resolve_settings({"strategy": "refine"}, {}, {}, "test_x")
    settings = resolve_settings({}, {}, {}, "test_x")
    assert settings.workspace is None and settings.from_scene == {"workspace", "feasible"}
    assert resolve_settings({"workspace": (0, 1, 0, 1)}, {}, {}, "t").from_scene == {"feasible"}


class synthetic_LeftoverScene:
    """Test double: its top view shows its state (100 after a reset without distractor, 200
    with one), as a real scene shows the last rollout's distractor and end state."""

    name = "synthetic_leftover"
    horizon = 2
    workspace = Workspace(0.0, 1.0, 0.0, 1.0)

    def __init__(self) -> None:
        self.shade = 0

    def is_feasible(self, x: float, y: float) -> bool:
        return True

    def reset(self, xy: object, seed: int) -> dict[str, np.ndarray]:
        self.shade = 100 if xy is None else 200
        return {"observation.state": np.zeros(1)}

    def step(self, action: object) -> tuple[dict[str, np.ndarray], bool]:
        return {"observation.state": np.zeros(1)}, True

    def success(self) -> bool:
        return True

    def top_view(self, size: int = 512) -> np.ndarray:
        return np.full((size, size, 3), self.shade, dtype=np.uint8)

    def top_view_extent(self) -> tuple[float, float, float, float]:
        return (0.0, 1.0, 0.0, 1.0)


class synthetic_Idle:
    def reset(self) -> None:
        pass

    def select_action(self, observation: object) -> np.ndarray:
        return np.zeros(1)


def test_the_top_view_is_drawn_from_a_freshly_reset_scene() -> None:
    settings = PbsSettings(Workspace(0.0, 1.0, 0.0, 1.0), grid=2, k=3)
    cell = PbsCell(0, 0, settings, "test_x.py::test_view")
    cell.cache = FactoryCache()
    cell.run(scene=synthetic_LeftoverScene, policy=synthetic_Idle)
    payload = cell.payload(with_top_view=True)
    assert payload["top_view"] is not None
    view = TopView.from_json(payload["top_view"])
    assert int(view.image.max()) == 100  # not 200: the last rollout's distractor is gone
    cell.cache.close()
