"""The committed JSON Schemas match what the code writes, and the plugin reads the store leniently.

Outcomes here are ``synthetic_*`` Bernoulli draws from each rollout's own seed, not a policy's.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.cli import main
from pytest_pbs.results.store import RunStore

SCHEMAS = ("report", "manifest", "rollout-log", "stored-run")

# The bundled example's kind of test (tabletop scene and its feasibility, labels, error outcomes
# with steps), with a synthetic outcome in place of the policy so it runs in seconds.
EXAMPLE_KIND_TEST = """
import os
os.environ.setdefault("MUJOCO_GL", "egl")
import numpy as np
import pytest
from pytest_pbs.sim import load_scene

SCENE = load_scene("tabletop", cameras=())
W = SCENE.workspace

def tabletop_feasible(x, y):
    return bool(SCENE.is_feasible(x, y))

def synthetic_failure_probability(x, y):
    return 0.9 if x > 0.05 and y < -0.05 else 0.1

@pytest.mark.pbs(workspace=(W.xmin, W.xmax, W.ymin, W.ymax), feasible=tabletop_feasible)
def test_policy_has_no_blind_spot(pbs_cell):
    pbs_cell.label(scene="tabletop", policy="synthetic-policy", instruction=SCENE.instruction)
    for position in pbs_cell.positions:
        rng = np.random.default_rng(position.seed)
        if position.k == 0 and pbs_cell.row == 0 and pbs_cell.col == 0:
            pbs_cell.record(position, failed=False, error="SimulationError: NaN", steps=3)
            continue
        failed = rng.random() < synthetic_failure_probability(position.x, position.y)
        pbs_cell.record(position, failed=bool(failed), steps=40)
"""

FLAT_TEST = """
import numpy as np
import pytest

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), k=6)
def test_policy(pbs_cell):
    for p in pbs_cell.positions:
        rng = np.random.default_rng(p.seed)
        pbs_cell.record(p, failed=bool(rng.random() < 0.2))
"""


@pytest.mark.parametrize("name", SCHEMAS)
def test_schemas_are_valid_draft_2020_12(name: str) -> None:
    import jsonschema

    folder = resources.files("pytest_pbs") / "schemas"
    schema = json.loads((folder / f"{name}.schema.json").read_text("utf-8"))
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)


@pytest.mark.sim
def test_the_example_kind_of_run_writes_files_that_match_the_schemas(
    pytester: pytest.Pytester, assert_dir_valid, assert_schema_valid
) -> None:
    pytest.importorskip("mujoco")
    pytest.importorskip("matplotlib")
    pytester.makepyfile(test_example_kind=EXAMPLE_KIND_TEST)
    result = pytester.runpytest(
        "-p", "no:xdist", "--pbs-grid=4", "--pbs-k=5", "--pbs-permutations=99",
        "--pbs-select=top:3", "--pbs-report=out", "--pbs-save=first",
    )  # fmt: skip
    assert result.ret in (0, 1), result.stdout.str()
    out = pytester.path / "out"
    files = assert_dir_valid(out)
    assert sorted(f.name.split(".", 1)[1] for f in files) == [
        "manifest.json",
        "report.json",
        "rollouts.jsonl",
    ]
    report = json.loads(next(out.glob("*.report.json")).read_text())
    assert report["scene"] == "tabletop" and report["n_errors"] == 1 and report["regions"]
    manifest = json.loads(next(out.glob("*.manifest.json")).read_text())
    assert manifest["positions"], "a selected region gets demo positions"
    (stored,) = (pytester.path / ".pbs").rglob("0001_*.json")
    assert_schema_valid(stored, "stored-run")
    # what the CLI writes from these files matches too
    for argv, written in (
        (["analyze", str(next(out.glob("*.jsonl"))), "--json", "a.json", "--quiet"], "a.json"),
        (["report", str(next(out.glob("*.report.json"))), "--manifest", "m.manifest.json"],
         "m.manifest.json"),
    ):  # fmt: skip
        assert main(argv) == 0  # pytester runs in its own folder
        assert_schema_valid(pytester.path / written)


def test_simulate_output_matches_the_report_schema(tmp_path: Path, assert_schema_valid) -> None:
    truth = tmp_path / "truth.npy"
    rates = np.full((7, 7), 0.1)
    rates[2:4, 2:4] = 0.7
    np.save(truth, rates)
    out = tmp_path / "sim.json"
    argv = ["simulate", "--truth", str(truth), "--budget", "245", "--repeats", "2", "--quiet"]
    assert main([*argv, "--json", str(out)]) == 0
    assert_schema_valid(out, "report")


def test_pbs_compare_skips_a_corrupt_stored_run_with_a_warning(
    pytester: pytest.Pytester, schema_exempt
) -> None:
    pytester.makepyfile(test_policy=FLAT_TEST)
    first = pytester.runpytest("-p", "no:xdist", "--pbs-grid=3", "--pbs-save=flat")
    assert first.ret == 0, first.stdout.str()
    (entry,) = (pytester.path / ".pbs").rglob("0001_*.json")
    corrupt = schema_exempt(entry.with_name("0002_deadbeef.json"))
    corrupt.write_text('{"tests": {"x": {"grid": ')
    # in a subprocess: the warning goes to that pytest's stderr, as in a user's run
    result = pytester.runpytest_subprocess("-p", "no:xdist", "--pbs-grid=3", "--pbs-compare=0001")
    text = result.stdout.str() + result.stderr.str()
    assert result.ret == 0, text
    assert "0002_deadbeef.json" in text and "skipped a stored run" in text
    assert "compared with stored run" in text
    # the store still lists the good run
    assert [r.path for r in RunStore(pytester.path / ".pbs", warn=lambda m: None).runs()] == [entry]
