"""Shared test doubles for the pure-core and CLI tests, and the strict switch of ``make test``.

Every double is named as such: ``synthetic_*`` values are generated Bernoulli failure fields,
not outcomes of any policy.

``PBS_REQUIRE_ALL=1`` (set by ``make test``) turns every skip into a failure: a test that skips
because the browser, the bundled checkpoint or an optional dependency the set-up installs is
missing then fails, naming the skip's reason, so that CI never passes on a half-built
environment. ``pytest.importorskip``, ``pytest.skip`` and ``skipif`` markers are all caught,
at collection and at run time; expected failures (``xfail``) are left alone.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Generator
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.workspace import Grid


def _import_the_drawing_stack() -> None:
    """Import matplotlib's figure and Agg modules once, before any in-process pytester run.

    pytester's in-process runs restore ``sys.modules`` afterwards, dropping every module first
    imported inside them. A matplotlib submodule dropped that way (``matplotlib.patches``, say)
    is imported again later as a new module while modules imported earlier keep the old one, and
    matplotlib then rejects its own ``Rectangle`` as a clip path ("Invalid arguments to
    set_clip_path"): a report test that ran after a plugin test in the same worker lost its
    heatmaps. Importing the stack here keeps one copy for the whole session.
    """
    try:
        import matplotlib
    except ImportError:
        return
    matplotlib.use("Agg", force=False)
    import matplotlib.backends.backend_agg
    import matplotlib.figure


_import_the_drawing_stack()


SyntheticField = Callable[..., tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]]
SyntheticRecords = Callable[..., list[RolloutRecord]]


def make_synthetic_failure_field(
    rates: npt.ArrayLike, k: int, rng: np.random.Generator
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Test double: ``k`` Bernoulli rollouts per cell of an ``N x N`` grid of failure rates.

    Returns the flat cell index (``row * N + col``) and the failure label of every rollout.
    """
    grid = np.asarray(rates, dtype=np.float64)
    cells = np.repeat(np.arange(grid.size, dtype=np.int64), k)
    failed = rng.random(cells.size) < grid.ravel()[cells]
    return cells, failed


def make_synthetic_records(
    rates: npt.ArrayLike, grid: Grid, k: int, rng: np.random.Generator
) -> list[RolloutRecord]:
    """Test double: rollout records with positions uniform in each cell, Bernoulli outcomes."""
    truth = np.asarray(rates, dtype=np.float64)
    records: list[RolloutRecord] = []
    for row, col in grid.cells():
        x0, x1, y0, y1 = grid.cell_bounds(row, col)
        for index in range(k):
            # Stay clear of the cell edges so rounding can never move a point across them.
            x = float(x0 + (x1 - x0) * rng.uniform(0.01, 0.99))
            y = float(y0 + (y1 - y0) * rng.uniform(0.01, 0.99))
            failed = bool(rng.random() < truth[row, col])
            records.append(RolloutRecord(x=x, y=y, failed=failed, cell=(row, col), k=index))
    return records


@pytest.fixture
def synthetic_failure_field() -> SyntheticField:
    """Factory of synthetic per-cell Bernoulli failure fields (see
    :func:`make_synthetic_failure_field`)."""
    return make_synthetic_failure_field


@pytest.fixture
def synthetic_records() -> SyntheticRecords:
    """Factory of synthetic rollout records (see :func:`make_synthetic_records`)."""
    return make_synthetic_records


def hot_spot_rates(n: int, base: float, cells: list[tuple[int, int]], lift: float) -> np.ndarray:
    """An ``n x n`` rate grid at ``base`` with ``lift`` added on ``cells`` (a planted PBS)."""
    rates = np.full((n, n), base)
    for row, col in cells:
        rates[row, col] += lift
    return rates


@pytest.fixture
def planted_rates() -> Callable[..., np.ndarray]:
    """Factory of rate grids with a planted blind spot (see :func:`hot_spot_rates`)."""
    return hot_spot_rates


#: Environment switch: when set (not empty, not ``0``), a skipped test is a failed one.
REQUIRE_ALL_ENV = "PBS_REQUIRE_ALL"


def require_all() -> bool:
    """Whether ``$PBS_REQUIRE_ALL`` asks for every test to run (``make test`` sets it)."""
    return os.environ.get(REQUIRE_ALL_ENV, "") not in ("", "0")


def _skip_reason(report: pytest.CollectReport | pytest.TestReport) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2]).removeprefix("Skipped: ")
    return str(longrepr)


def _fail_skip(report: pytest.CollectReport | pytest.TestReport) -> None:
    """Turn a skip (not an xfail) into a failure that names the skip's reason."""
    if not report.skipped or hasattr(report, "wasxfail") or not require_all():
        return
    reason = _skip_reason(report)
    report.outcome = "failed"
    report.longrepr = (
        f"skipped under {REQUIRE_ALL_ENV}=1, which requires every test to run: {reason}\n"
        f"Install what is missing (make setup / make setup-libero), or unset {REQUIRE_ALL_ENV} "
        "to let it skip."
    )


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, Any, None]:
    """Under ``$PBS_REQUIRE_ALL``, a test that skips (setup or call) fails instead."""
    outcome = yield
    _fail_skip(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(
    collector: pytest.Collector,
) -> Generator[None, Any, None]:
    """Under ``$PBS_REQUIRE_ALL``, a module that skips at import (``importorskip``) fails."""
    outcome = yield
    _fail_skip(outcome.get_result())


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test that runs pytest itself (the ``pytester`` fixture) is ``slow``: each run starts a
    pytest session with the plugin, seconds apiece, so ``make test-fast`` leaves them to
    ``make test``."""
    for item in items:
        if "pytester" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)


# --- JSON Schemas of the files pytest-pbs writes -------------------------------------------


def _schema(name: str) -> dict[str, Any]:
    folder = resources.files("pytest_pbs") / "schemas"
    loaded: dict[str, Any] = json.loads((folder / f"{name}.schema.json").read_text("utf-8"))
    return loaded


def _validator(name: str) -> Any:
    import jsonschema
    import referencing

    report = referencing.Resource.from_contents(_schema("report"))
    registry = referencing.Registry().with_resource(report.id() or "", report)
    schema = _schema(name)
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema, registry=registry)


def schema_kind(path: Path) -> str:
    """The schema of a file pytest-pbs writes, chosen by its name."""
    name = path.name
    if name.endswith(".rollouts.jsonl") or name.endswith(".jsonl"):
        return "rollout-log"
    if name.endswith(".manifest.json"):
        return "manifest"
    if path.parent.parent.name == ".pbs" or (path.parent.name == ".pbs"):
        return "stored-run"
    return "report"


def assert_valid(path: str | Path, kind: str | None = None) -> None:
    """Assert that a written file validates against its JSON Schema in ``pytest_pbs/schemas``.

    ``kind`` (``report``, ``manifest``, ``rollout-log``, ``stored-run``) defaults to the one its
    name says: ``*.report.json`` or any other ``.json`` a report, ``*.manifest.json`` a manifest,
    ``*.jsonl`` a rollout log (every line: a header line first, then record lines), a file
    under ``.pbs/<machine>/`` a stored run.
    """
    file = Path(path)
    chosen = kind or schema_kind(file)
    validator = _validator(chosen)
    if chosen == "rollout-log":
        lines = [line for line in file.read_text("utf-8").splitlines() if line.strip()]
        assert lines, f"{file}: empty rollout log"
        for number, line in enumerate(lines, start=1):
            obj = json.loads(line)
            errors = [e.message for e in validator.iter_errors(obj)]
            assert not errors, f"{file}:{number}: {errors}"
            if number > 1:
                assert "header" not in obj or "x" in obj, f"{file}:{number}: header not first"
        return
    document = json.loads(file.read_text("utf-8"))
    errors = [f"{list(e.absolute_path)}: {e.message}" for e in validator.iter_errors(document)]
    assert not errors, f"{file} breaks the {chosen} schema: {errors}"


def assert_all_valid(directory: str | Path) -> list[Path]:
    """:func:`assert_valid` on every report, manifest and rollout log under ``directory``."""
    root = Path(directory)
    files = sorted(
        [*root.rglob("*.report.json"), *root.rglob("*.manifest.json"), *root.rglob("*.jsonl")]
    )
    # the rollout journal (<stem>.journal/) has its own line format, checked by its reader
    files = [f for f in files if not any(part.endswith(".journal") for part in f.parts)]
    for file in files:
        assert_valid(file)
    return files


SchemaCheck = Callable[..., None]

_EXEMPT = pytest.StashKey[set[Path]]()


def written_files(root: Path) -> list[Path]:
    """Every report, manifest, rollout log and stored run under ``root``, by file name."""
    found = [*root.rglob("*.report.json"), *root.rglob("*.manifest.json")]
    found += root.rglob("*.rollouts.jsonl")
    found += [
        p for p in root.rglob("*.json") if p.parent.parent.name == ".pbs" and p.name[:4].isdigit()
    ]
    return sorted(set(found))


@pytest.fixture(scope="session")
def assert_schema_valid() -> SchemaCheck:
    """:func:`assert_valid`: check a written report, manifest, rollout log or stored run."""
    return assert_valid


@pytest.fixture(scope="session")
def assert_dir_valid() -> Callable[[str | Path], list[Path]]:
    """:func:`assert_all_valid`: check every pytest-pbs file under a directory."""
    return assert_all_valid


@pytest.fixture
def schema_exempt(request: pytest.FixtureRequest) -> Callable[[Path], Path]:
    """Mark a deliberately malformed file so :func:`_written_files_match_the_schemas` skips it."""
    exempt = request.node.stash.setdefault(_EXEMPT, set())

    def mark(path: Path) -> Path:
        exempt.add(Path(path).resolve())
        return path

    return mark


@pytest.fixture(autouse=True)
def _written_files_match_the_schemas(request: pytest.FixtureRequest) -> Any:
    """After every test: each report, manifest, rollout log and stored run it wrote (under its
    ``tmp_path`` or its ``pytester`` folder) validates against ``pytest_pbs/schemas``.

    A test that writes a malformed file on purpose names it with the ``schema_exempt`` fixture.
    """
    # requested before the test runs, so they are torn down after this check
    roots = [
        request.getfixturevalue(name).path if name == "pytester" else request.getfixturevalue(name)
        for name in ("tmp_path", "pytester")
        if name in request.fixturenames
    ]
    yield
    exempt = request.node.stash.get(_EXEMPT, set())
    for root in roots:
        for file in written_files(Path(root)):
            if file.resolve() not in exempt:
                assert_valid(file)
