"""What an adversarial pass broke in the plugin, each pinned by a test (pytester, synthetic tests).

Every case failed before its fix: silently wrong results, lost rollouts or raw tracebacks.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError

# Test double: a flat synthetic failure field drawn from each rollout's own seed.
SYNTHETIC = """
import numpy as np
import pytest

@pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0){extra})
def test_policy(pbs_cell):
    for position in pbs_cell.positions:
        failed = bool(np.random.default_rng(position.seed).random() < 0.3)
        pbs_cell.record(position, failed=failed)
"""


def _report(directory: Path) -> dict:
    (path,) = directory.glob("*.report.json")
    return json.loads(path.read_text())


def _log_seeds(directory: Path) -> set[int]:
    (path,) = directory.glob("*.rollouts.jsonl")
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    return {line["seed"] for line in lines[1:]}


def test_marker_seed_random_is_one_draw_for_the_whole_session(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(SYNTHETIC.format(extra=', grid=4, k=3, seed="random"'))
    result = pytester.runpytest("-n", "2", "--pbs-report=out", "--pbs-permutations=19")
    result.assert_outcomes(passed=16)
    report = _report(pytester.path / "out")
    seed = report["settings"]["seed"]
    # every rollout seed must derive from the reported run seed: rerun with it and compare
    pytester.makepyfile(SYNTHETIC.format(extra=f", grid=4, k=3, seed={seed}"))
    fixed = pytester.runpytest("-n", "2", "--pbs-report=fixed", "--pbs-permutations=19")
    fixed.assert_outcomes(passed=16)
    assert _log_seeds(pytester.path / "fixed") == _log_seeds(pytester.path / "out")


@pytest.mark.parametrize("permutations", ["1", "10"])
def test_too_few_permutations_for_alpha_is_a_usage_error(
    pytester: pytest.Pytester, permutations: str
) -> None:
    pytester.makepyfile(SYNTHETIC.format(extra=", grid=2, k=2"))
    result = pytester.runpytest(f"--pbs-permutations={permutations}", "-p", "no:xdist")
    assert result.ret != 0
    result.stdout.fnmatch_lines([f"*permutations R = {permutations} with alpha = 0.05*"])
    assert "passed" not in result.stdout.str().splitlines()[-1]


def test_a_cell_that_records_nothing_is_named_and_fails_the_gate(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        """
        import pytest

        @pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=3)
        def test_policy(pbs_cell):
            if (pbs_cell.row, pbs_cell.col) == (1, 1):
                return  # forgot to record
            for position in pbs_cell.positions:
                pbs_cell.record(position, failed=False)
        """
    )
    result = pytester.runpytest("--pbs-report=out", "--pbs-permutations=99", "-p", "no:xdist")
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    result.stdout.fnmatch_lines(["*1 of 4 cells recorded no rollout (r1c1*"])
    assert _report(pytester.path / "out")["empty_cells"] == [[1, 1]]


@pytest.mark.parametrize("mode", [["-p", "no:xdist"], ["-n", "2"]], ids=["no-xdist", "n2"])
def test_parametrize_ids_that_look_like_cells_keep_their_variants_apart(
    pytester: pytest.Pytester, mode: list[str]
) -> None:
    pytester.makepyfile(
        """
        import pytest

        @pytest.mark.parametrize("variant", [0, 1], ids=["r0c0", "r1c1"])
        @pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=2)
        def test_policy(pbs_cell, variant):
            for position in pbs_cell.positions:
                pbs_cell.record(position, failed=False)
        """
    )
    result = pytester.runpytest("--pbs-report=out", "--pbs-permutations=99", *mode)
    result.assert_outcomes(passed=8)
    reports = sorted((pytester.path / "out").glob("*.report.json"))
    assert len(reports) == 2
    for path in reports:
        assert json.loads(path.read_text())["n_rollouts"] == 8


def test_report_dir_that_is_a_file_is_refused_before_any_rollout(
    pytester: pytest.Pytester,
) -> None:
    pytester.makepyfile(SYNTHETIC.format(extra=", grid=2, k=2"))
    (pytester.path / "taken").write_text("a file")
    result = pytester.runpytest("--pbs-report=taken", "-p", "no:xdist")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*report directory --pbs-report 'taken' is a file*"])


def test_multi_stage_strategy_with_a_random_seed_is_refused(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(SYNTHETIC.format(extra=", grid=2, k=6"))
    result = pytester.runpytest(
        "--pbs-strategy=adaptive", "--pbs-seed=random", "--pbs-report=out", "-p", "no:xdist"
    )
    assert result.ret != 0
    result.stdout.fnmatch_lines(["*runs in stages*'random' seed*"])


@pytest.mark.parametrize(
    ("body", "message"),
    [
        (
            "pbs_cell.record(type(p)(p.x, p.y, p.seed, p.k, 9, 9), failed=False)",
            "*position 0 of cell r9c9 recorded in cell r*",
        ),
        (
            "pbs_cell.record(__import__('types').SimpleNamespace(x=p.x + 5, y=p.y), failed=False)",
            "*lies outside the cell*",
        ),
        (
            "pbs_cell.record(p, failed=False); pbs_cell.record(p, failed=False)",
            "*recorded twice*",
        ),
        ("pbs_cell.record(p, failed=False, steps='many')", "*steps must be an integer*"),
    ],
    ids=["other-cell", "outside", "twice", "steps"],
)
def test_record_refuses_what_would_corrupt_the_map(
    pytester: pytest.Pytester, body: str, message: str
) -> None:
    pytester.makepyfile(
        f"""
        import pytest

        @pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=2)
        def test_policy(pbs_cell):
            p = pbs_cell.positions[0]
            {body}
        """
    )
    result = pytester.runpytest("-p", "no:xdist", "--pbs-permutations=99")
    result.stdout.fnmatch_lines([message])
    assert result.ret != 0


def test_record_in_fixture_teardown_raises_instead_of_being_lost(
    pytester: pytest.Pytester,
) -> None:
    pytester.makepyfile(
        """
        import pytest

        @pytest.fixture
        def late(pbs_cell):
            yield
            pbs_cell.record(pbs_cell.positions[0], failed=True)

        @pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=1, k=1)
        def test_policy(pbs_cell, late):
            pass
        """
    )
    result = pytester.runpytest("-p", "no:xdist", "--pbs-permutations=99")
    result.stdout.fnmatch_lines(["*called after the test ended*"])
    assert result.ret != 0


def test_baseline_on_another_grid_is_refused_at_collection(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(SYNTHETIC.format(extra=", k=2"))
    first = pytester.runpytest("--pbs-grid=2", "--pbs-report=base", "-p", "no:xdist")
    assert first.ret in (0, 1)
    result = pytester.runpytest("--pbs-grid=3", "--pbs-baseline=base", "-p", "no:xdist")
    assert result.ret == pytest.ExitCode.USAGE_ERROR or result.ret == 2
    out = result.stdout.str()
    assert "2x2 grid" in out and "3x3" in out
    assert "passed" not in out.splitlines()[-1]  # no rollout ran
    assert "exit code 1" not in out


def test_feasible_must_return_a_bool(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        """
        import pytest

        @pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=1, k=2, feasible=lambda x, y: "no")
        def test_policy(pbs_cell):
            for position in pbs_cell.positions:
                pbs_cell.record(position, failed=False)
        """
    )
    result = pytester.runpytest("-p", "no:xdist", "--pbs-permutations=99")
    result.stdout.fnmatch_lines(["*returned 'no'*it must return True or False*"])
    assert result.ret != 0


def test_feasible_rejecting_everything_says_so(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(
        """
        import pytest

        @pytest.mark.pbs(workspace=(0.0, 1.0, 0.0, 1.0), grid=2, k=2, feasible=lambda x, y: False)
        def test_policy(pbs_cell):
            for position in pbs_cell.positions:
                pbs_cell.record(position, failed=False)
        """
    )
    result = pytester.runpytest("-p", "no:xdist", "--pbs-permutations=99")
    result.stdout.fnmatch_lines(["*feasible= rejected every draw*"])
    assert "call pbs_cell.record()" not in result.stdout.str()
    assert result.ret == pytest.ExitCode.TESTS_FAILED


def test_huge_grid_is_a_usage_error_not_a_memory_error(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(SYNTHETIC.format(extra=""))
    result = pytester.runpytest("--pbs-grid=10000", "-p", "no:xdist")
    result.stdout.fnmatch_lines(["*grid 10000*above the limit*"])
    big_k = pytester.runpytest("--pbs-k=10000000", "-p", "no:xdist")
    big_k.stdout.fnmatch_lines(["*rollouts*more than max_rollouts*--pbs-max-rollouts=*"])


def test_workspace_whose_width_overflows_is_refused() -> None:
    with pytest.raises(PbsInputError, match="overflows"):
        Workspace(-1e308, 1e308, 0.0, 1.0)


def test_native_toml_ini_accepts_numbers(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(SYNTHETIC.format(extra=""))
    pytester.makefile(
        ".toml", pyproject="[tool.pytest]\npbs_grid = 2\npbs_k = 2\npbs_permutations = 99\n"
    )
    result = pytester.runpytest("-p", "no:xdist", "--pbs-report=out")
    result.assert_outcomes(passed=4)
    assert _report(pytester.path / "out")["grid"] == 2


def test_reproduce_line_is_the_full_invocation(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(SYNTHETIC.format(extra=""))
    result = pytester.runpytest(
        "-p", "no:xdist", "--pbs-grid=2", "--pbs-k=2", "--pbs-seed=5", "--pbs-permutations=99"
    )
    result.stdout.fnmatch_lines(
        [
            "*reproduce: pytest -p no:xdist --pbs-grid=2 --pbs-k=2 --pbs-permutations=99 * "
            "--pbs-seed=5"
        ]
    )


def test_empty_strategy_is_refused(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(SYNTHETIC.format(extra=", grid=2, k=2"))
    result = pytester.runpytest("--pbs-strategy=", "-p", "no:xdist")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*empty value from command-line option --pbs-strategy*"])
