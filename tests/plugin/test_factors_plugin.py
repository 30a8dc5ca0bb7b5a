"""Factor axes through pytester: items, seeds, factors JSON and errors, under every xdist mode."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pytest_pbs.core.files import validate_document

MODES = {
    "no-xdist": ["-p", "no:xdist"],
    "n0": ["-n", "0"],
    "n2": ["-n", "2"],
}

# Test double: a synthetic failure field whose blind spot (the low-x, low-y cell) exists only
# for distractor "b"; each rollout's outcome is drawn from its own seed.
FACTOR_TEST = """
import json, os
import numpy as np
import pytest

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=3, k=8, factors={factors})
def test_x(pbs_cell):
    out = os.environ.get("PBS_POSITIONS_OUT")
    for p in pbs_cell.positions:
        rng = np.random.default_rng(p.seed)
        spot = pbs_cell.factors.get("d") == "b" and p.x < 1 / 3 and p.y < 1 / 3
        pbs_cell.record(p, failed=bool(rng.random() < (0.9 if spot else 0.05)))
    if out:
        drawn = [[p.x, p.y, p.seed] for p in pbs_cell.positions]
        line = [pbs_cell.test_key, pbs_cell.factors, drawn]
        with open(os.path.join(out, f"{{os.getpid()}}.jsonl"), "a") as f:
            f.write(json.dumps(line) + "\\n")
"""


def _positions(folder: Path) -> dict[str, list]:
    seen: dict[str, list] = {}
    for path in folder.glob("*.jsonl"):
        for line in path.read_text().splitlines():
            key, _levels, positions = json.loads(line)
            seen.setdefault(key, []).append(positions)
    return {k: sorted(v) for k, v in seen.items()}


@pytest.mark.parametrize("mode", list(MODES))
def test_factor_items_seeds_and_reports(
    pytester: pytest.Pytester, mode: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytester.makepyfile(test_f=FACTOR_TEST.format(factors='{"d": ["a", "b"]}'))
    positions = pytester.path / "positions"
    positions.mkdir()
    monkeypatch.setenv("PBS_POSITIONS_OUT", str(positions))
    out = pytester.path / "rep"
    result = pytester.runpytest_subprocess(
        *MODES[mode], "--pbs-seed=4", f"--pbs-report={out}", "--pbs-permutations=99", "-v"
    )
    result.assert_outcomes(passed=18)  # 2 levels x 9 cells
    result.stdout.fnmatch_lines(
        [
            "*test_f.py::test_x?d=a-r0c0?*",
            "*factors of test_f.py::test_x:*",
            "*d: CHANGES the failure rate*",
            "*the blind spots depend on: d*",
        ]
    )
    doc = json.loads((out / "test_f__test_x.factors.json").read_text())
    validate_document(doc, "factors", "factors JSON")
    assert doc["depends_on"] == ["d"]
    assert [c["levels"] for c in doc["combinations"]] == [{"d": "a"}, {"d": "b"}]
    assert (out / "test_f__test_x.factors.html").is_file()
    assert "test_f.py::test_x: factors (depends on d)" in (out / "index.html").read_text()
    for level in ("a", "b"):
        report = json.loads((out / f"test_f__test_x_d_{level}.report.json").read_text())
        assert report["levels"] == {"d": level}
        manifest = json.loads((out / f"test_f__test_x_d_{level}.manifest.json").read_text())
        assert manifest["levels"] == {"d": level}
    seen = _positions(positions)
    # each level draws its own positions; the same in every mode (a function of seed, cell, k)
    assert set(seen) == {"test_f.py::test_x[d=a]", "test_f.py::test_x[d=b]"}
    assert seen["test_f.py::test_x[d=a]"] != seen["test_f.py::test_x[d=b]"]
    reference = pytester.path.parent / "factor_positions_reference.json"
    if mode == "no-xdist":
        reference.write_text(json.dumps(seen))
    elif reference.is_file():
        assert json.loads(reference.read_text()) == seen


def test_no_factors_keeps_item_ids_and_seeds(pytester: pytest.Pytester) -> None:
    """Without factors= the ids are the plain cells and the positions the run seed's."""
    pytester.makepyfile(
        test_plain="""
import pytest
from pytest_pbs.core.seeding import cell_positions

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=2, k=3)
def test_x(pbs_cell):
    expected = cell_positions(pbs_cell.grid, pbs_cell.row, pbs_cell.col, 3, 5)
    assert pbs_cell.positions == expected
    assert pbs_cell.factors == {}
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=False)
"""
    )
    result = pytester.runpytest("-p", "no:xdist", "--pbs-seed=5", "--collect-only", "-q")
    result.stdout.fnmatch_lines(["test_plain.py::test_x[[]r0c0]", "test_plain.py::test_x[[]r1c1]"])
    assert "d=" not in result.stdout.str()
    pytester.runpytest("-p", "no:xdist", "--pbs-seed=5").assert_outcomes(passed=4)


@pytest.mark.parametrize(
    ("factors", "named"),
    [
        ('{"d": ["a"]}', "factor 'd' (marker argument factors= of test_f.py::test_x) has 1 level"),
        ('{"yaw": (10, -10, 3)}', "lo 10 must be below hi -10"),
        ('{"d": "ab"}', "factor 'd' (marker argument factors= of test_f.py::test_x) is 'ab'"),
    ],
)
def test_bad_factor_specs_are_usage_errors(
    pytester: pytest.Pytester, factors: str, named: str
) -> None:
    pytester.makepyfile(test_f=FACTOR_TEST.format(factors=factors))
    result = pytester.runpytest("-p", "no:xdist")
    assert result.ret == pytest.ExitCode.USAGE_ERROR or result.ret == pytest.ExitCode.INTERRUPTED
    assert named in result.stdout.str()


def test_run_calls_the_scene_factory_with_the_levels(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        test_run="""
import functools
import pytest
from pytest_pbs.run.scene_defaults import levelled
from pytest_pbs.sim.tabletop import TabletopScene

def no_factors():
    return TabletopScene(cameras=())

@pytest.mark.pbs(workspace=(0.05, 0.15, 0.05, 0.15), grid=1, k=1,
                 factors={"distractor": ["orange_cube", "green_cylinder"]})
def test_levels(pbs_cell):
    built = []

    class Probe:
        pass

    factory = functools.partial(TabletopScene, cameras=())
    scene = levelled(factory, pbs_cell.factors, "here")()
    assert scene.distractor == pbs_cell.factors["distractor"]
    scene.close()
    with pytest.raises(Exception, match="takes no keyword argument 'distractor'"):
        levelled(no_factors, pbs_cell.factors, "here")
    for p in pbs_cell.positions:
        pbs_cell.record(p, failed=False)
"""
    )
    pytester.runpytest("-p", "no:xdist", "--pbs-permutations=99").assert_outcomes(passed=2)


# Levels pytest escapes in item ids (non-ASCII, a backslash) and one it leaves alone: the blind
# spot exists for the non-ASCII level only.
ESCAPED_LEVELS_TEST = r"""
import numpy as np
import pytest

@pytest.mark.pbs(workspace=(0, 1, 0, 1), grid=3, k=8, factors={"d": ["tasse_ü", "a\\b", "plain"]})
def test_x(pbs_cell):
    for p in pbs_cell.positions:
        rng = np.random.default_rng(p.seed)
        spot = pbs_cell.factors["d"] == "tasse_ü" and p.x < 1 / 3 and p.y < 1 / 3
        pbs_cell.record(p, failed=bool(rng.random() < (0.9 if spot else 0.05)))
"""


#: pytest's ini option that keeps ids unescaped (the raw level is then the id).
NO_ESCAPING = ["-o", "disable_test_id_escaping_and_forfeit_all_rights_to_community_support=true"]


@pytest.mark.parametrize(
    "args", [*MODES.values(), MODES["no-xdist"] + NO_ESCAPING], ids=[*MODES, "unescaped-ids"]
)
def test_levels_pytest_escapes_in_item_ids_are_compared(
    pytester: pytest.Pytester, args: list[str]
) -> None:
    """A non-ASCII level and one with a backslash are compared with the others, in every mode.

    pytest escapes both in the item id (``tasse_\\xfc``, ``a\\\\b``); the levels group by the id
    pytest made, so the three combinations form one factor group, not three lone ones.
    """
    pytester.makepyfile(test_f=ESCAPED_LEVELS_TEST)
    out = pytester.path / "rep"
    result = pytester.runpytest_subprocess(
        *args, "--pbs-seed=4", f"--pbs-report={out}", "--pbs-permutations=99"
    )
    result.assert_outcomes(passed=27)  # 3 levels x 9 cells
    assert result.ret == pytest.ExitCode.TESTS_FAILED  # the blind spot of level "tasse_ü"
    result.stdout.fnmatch_lines(
        ["*factors of test_f.py::test_x:*", "*d: CHANGES the failure rate*", "*depend on: d*"]
    )
    assert "depend on none" not in result.stdout.str()
    doc = json.loads((out / "test_f__test_x.factors.json").read_text(encoding="utf-8"))
    assert doc["test"] == "test_f.py::test_x"
    assert [c["levels"] for c in doc["combinations"]] == [
        {"d": "tasse_ü"},
        {"d": "a\\b"},
        {"d": "plain"},
    ]
    assert doc["depends_on"] == ["d"]
