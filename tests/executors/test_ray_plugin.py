"""``--pbs-executor=ray`` through pytester: the same cell table as ``-n 0`` and ``-n 2``
rollout by rollout, the usage errors, and no Ray import unless the executor is chosen.

The Ray runs start a local loopback cluster (``--pbs-ray-address=local``) and are marked
``slow``; the scene and policy are the ``synthetic_*`` test doubles of ``synthetic_slow``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pytest_pbs.errors import PbsInputError
from pytest_pbs.run.executors import ExecutorSettings, executor_settings

HERE = Path(__file__).resolve().parent

RUN_TEST = """
from functools import partial

import pytest

from synthetic_slow import SyntheticBatchedPolicy, SyntheticSlowScene


@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=3, k=5)
def test_run(pbs_cell):
    results = pbs_cell.run(scene=partial(SyntheticSlowScene, 0.0), policy=SyntheticBatchedPolicy)
    assert len(results) == len(pbs_cell.records) == 5
"""


def _rollouts(directory: Path) -> list[tuple]:  # type: ignore[type-arg]
    (path,) = sorted(directory.glob("*.rollouts.jsonl"))
    rows = [json.loads(line) for line in path.read_text().splitlines()[1:]]
    return sorted(
        (r["cell"][0], r["cell"][1], r["k"], r["x"], r["y"], r["seed"], r["failed"], r["steps"])
        for r in rows
    )


def _write(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(synthetic_slow=(HERE / "synthetic_slow.py").read_text())
    pytester.makepyfile(test_run=RUN_TEST)


def test_settings_are_validated_naming_their_source() -> None:
    where = "command-line option --pbs-ray-gpus"
    assert executor_settings({}) == ExecutorSettings()
    got = executor_settings(
        {"executor": ("ray", "x"), "ray_gpus": ("0.25", where), "ray_actors": ("3", "y")}
    )
    assert (got.name, got.ray_gpus, got.ray_actors) == ("ray", 0.25, 3)
    with pytest.raises(PbsInputError, match="ray_gpus '-1' from command-line option --pbs-ray"):
        executor_settings({"ray_gpus": ("-1", where)})
    with pytest.raises(PbsInputError, match="must be a number > 0"):
        executor_settings({"ray_cpus": ("0", "z")})
    with pytest.raises(PbsInputError, match="choose one of process, ray"):
        executor_settings({"executor": ("dask", "ini option pbs_executor")})
    with pytest.raises(PbsInputError, match="integer >= 1"):
        executor_settings({"ray_actors": ("0", "w")})


def test_a_missing_ray_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    from pytest_pbs.errors import PbsMissingExtraError
    from pytest_pbs.run.executors.ray_executor import import_ray

    monkeypatch.setitem(__import__("sys").modules, "ray", None)
    with pytest.raises(PbsMissingExtraError, match=r"pytest-pbs\[ray\]"):
        import_ray()


def test_ray_with_xdist_workers_is_a_usage_error(pytester: pytest.Pytester) -> None:
    _write(pytester)
    result = pytester.runpytest_subprocess("-n", "2", "--pbs-executor=ray")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*--pbs-executor=ray cannot be combined with -n 2*"])
    result = pytester.runpytest_subprocess("-p", "no:xdist", "--pbs-executor=spark")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*invalid executor 'spark' from command-line option*"])


def test_nothing_imports_ray_unless_chosen(pytester: pytest.Pytester) -> None:
    _write(pytester)
    pytester.makeconftest(
        "import sys\n"
        "def pytest_unconfigure(config):\n"
        "    print('RAY IMPORTED', 'ray' in sys.modules)\n"
    )
    result = pytester.runpytest_subprocess("-p", "no:xdist", "-s", "-k", "r0c0")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["*RAY IMPORTED False*"])


@pytest.mark.slow
def test_an_unreachable_cluster_is_a_usage_error_naming_it(
    pytester: pytest.Pytester, ray_env: Path
) -> None:
    pytest.importorskip("ray")
    _write(pytester)
    empty = pytester.path / "no-cluster"
    empty.mkdir()
    pytester._monkeypatch.setenv("RAY_TMPDIR", str(empty))  # no cluster address file there
    result = pytester.runpytest_subprocess(
        "-p", "no:xdist", "--pbs-executor=ray", "--pbs-ray-address=auto"
    )
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*cannot reach the Ray cluster at 'auto'*ray start --head*"])


@pytest.mark.slow
def test_the_cell_table_is_that_of_n0_and_n2_rollout_by_rollout(
    pytester: pytest.Pytester, ray_env: Path
) -> None:
    pytest.importorskip("ray")
    _write(pytester)
    logs = {}
    runs = {
        "n0-b1": ["-n", "0", "--pbs-batch=1"],
        "n2-b1": ["-n", "2", "--pbs-batch=1"],
        "ray-b1": ["-p", "no:xdist", "--pbs-executor=ray", "--pbs-batch=1"],
        "ray-b3": ["-p", "no:xdist", "--pbs-executor=ray", "--pbs-batch=3", "--pbs-control"],
    }
    for name, args in runs.items():
        out = pytester.path / f"rep-{name}"
        result = pytester.runpytest_subprocess(
            *args, "--pbs-seed=7", f"--pbs-report={out}", "--pbs-ray-address=local"
        )
        result.assert_outcomes(passed=18 if "--pbs-control" in args else 9)
        logs[name] = _rollouts(out)
        if name.startswith("ray"):
            report = json.loads(next(out.glob("*.report.json")).read_text())
            assert (report["scene"], report["policy"]) == (
                "synthetic-slow",
                "SyntheticBatchedPolicy",
            )
            assert (out / "test_run__test_run.topview.png").exists()  # the actor's top view
    assert len(logs["n0-b1"]) == 45
    assert all(log == logs["n0-b1"] for log in logs.values()), "outcomes depend on the executor"
