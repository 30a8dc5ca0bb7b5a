"""``PbsCell``: what a pbs-marked test sees of its grid cell (the ``pbs_cell`` fixture)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from pytest_pbs.core.defaults import DEFAULT_DEMOS, TOP_VIEW_SIZE
from pytest_pbs.core.factors import Level, escaped_id, level_id, level_indices, level_seed
from pytest_pbs.core.interfaces import BatchedPolicy, Policy, Scene
from pytest_pbs.core.payload import CellPayload, control_ignored_warning
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.seeding import Feasibility, Position, cell_positions
from pytest_pbs.core.topview import TopView, TopViewJson
from pytest_pbs.core.workspace import Grid
from pytest_pbs.errors import PbsInputError, PbsUsageError
from pytest_pbs.options import PbsSettings
from pytest_pbs.report.manifest import demo_draws
from pytest_pbs.run.jobs import checked_steps
from pytest_pbs.run.journal import CellJournal
from pytest_pbs.run.scene_defaults import SCENE_DEFAULTS, completed_from_scene, levelled

if TYPE_CHECKING:
    from pytest_pbs.run.executors import CellWork, Executor
    from pytest_pbs.run.rollout import FactoryCache, RolloutResult

__all__ = [
    "CellPayload",
    "PbsCell",
    "control_ignored_warning",
]  # the first and last from core.payload


class PbsCell:
    """One grid cell of a pbs-marked test: its positions and the outcomes recorded there.

    Attributes
    ----------
    row, col : int
        The cell (row 0 = smallest y).
    settings : PbsSettings
        The test's resolved settings (workspace, grid, K, seed, thresholds).
    test_key : str
        Id of the pbs test the cell belongs to (the node id without the cell parameter).
    stage : int
        Stage of a multi-stage search strategy (0 for ``uniform``).
    arm : str
        ``"distractor"``, or ``"control"`` for the matched control arm of ``--pbs-control``
        (same positions and seeds, distractor removed: see :attr:`distractor_present`).
    labels : dict
        ``scene``, ``policy``, ``instruction``... set with :meth:`label`, shown in reports.
    factors : dict
        This item's factor levels, ``{name: level}`` (``{}`` for a test without
        ``factors=``). :meth:`run` calls the scene factory with them as keyword arguments.
    """

    def __init__(
        self,
        row: int,
        col: int,
        settings: PbsSettings,
        test_key: str,
        arm: str = "distractor",
        *,
        stage: int = 0,
        positions: list[Position] | None = None,
        feasible_cell: bool = True,
        early_stage: int = 0,
        k_range: tuple[int, int] | None = None,
        factors: Mapping[str, Level] | None = None,
    ) -> None:
        self.row = row
        self.col = col
        #: The settings; a marker without ``workspace=`` / ``feasible=`` gets the scene's own
        #: once :meth:`run` builds it (and every later cell of the test in this process).
        self.settings = SCENE_DEFAULTS.get(settings, test_key)
        self.test_key = test_key
        self.arm = arm
        self.stage = stage
        #: Stage of ``--pbs-early-stop`` and the rollout indices it runs (``None``: all K).
        self.early_stage = early_stage
        self._k_range = k_range
        self.labels: dict[str, str] = {}
        self._scene: Any = None
        #: Set when the test's ``feasible=`` rejected every draw of the cell.
        self.rejected_by_feasible = False
        self._closed = False
        self._grid: Grid | None = None
        # A search strategy other than uniform hands the cell its positions for this stage.
        self._positions: list[Position] | None = positions
        self._feasible_cell = feasible_cell
        self._records: list[RolloutRecord] = []
        # what record() has seen, for its duplicate checks in O(1)
        self._recorded_k: set[int] = set()
        self._recorded_xy: set[tuple[float, float]] = set()
        # the rollout journal (--pbs-report / xdist) and what --pbs-resume reuses from it
        self._journal: CellJournal | None = None
        self._planned = False
        self._reused: dict[int, RolloutRecord] = {}
        #: Where :meth:`run` gets its scenes and policy (the plugin sets its worker's cache).
        self.cache: FactoryCache | None = None
        #: Who runs :meth:`run`'s rollouts when not this process (``--pbs-executor``), and
        #: ``plan(test_key)``, the work of every cell item of a test (the plugin sets both).
        self.executor: Executor | None = None
        self.plan: Callable[[str], Sequence[CellWork]] | None = None
        self._top_view_json: TopViewJson | None = None
        self.factors: dict[str, Level] = dict(factors or {})
        #: Seed of this item's draws: the run seed, or its level combination's level seed.
        self.draw_seed = level_seed(
            settings.seed, level_indices(settings.factors, self.factors) if self.factors else ()
        )

    @property
    def factor_group(self) -> str:
        """The test key without this item's level part (the key itself without factors)."""
        if not self.factors:
            return self.test_key
        raw = level_id(self.factors)
        key = self.test_key
        # pytest escapes the id (non-ASCII, backslashes) unless told not to: try both forms
        for part in dict.fromkeys((escaped_id(raw), raw)):
            for inner, outer in ((f"[{part}]", ""), (f"-{part}]", "]")):
                if key.endswith(inner):
                    return key[: -len(inner)] + outer
        return key

    def __repr__(self) -> str:
        return f"PbsCell(r{self.row}c{self.col} of {self.test_key})"

    @property
    def grid(self) -> Grid:
        """The search grid over the workspace (the scene's, once :meth:`run` took it)."""
        if self._grid is None:
            try:
                workspace = self.settings.require_workspace()
            except PbsInputError as exc:
                raise PbsInputError(f"{self.test_key}[r{self.row}c{self.col}]: {exc}") from None
            self._grid = Grid(workspace, self.settings.grid)
        return self._grid

    def _take_scene_defaults(self, scene: Scene, where: str) -> None:
        """Fill in what the marker left to the scene (its ``workspace``, ``is_feasible``), for
        this cell and the test's later cells in this process.

        Raises
        ------
        PbsInputError
            If the scene has no workspace to give, or the positions were drawn before.
        """
        if not self.settings.from_scene:
            return
        if self._positions is not None:
            raise PbsInputError(
                f"{where}: pbs_cell.positions was read before run(), which takes the scene's "
                "workspace and feasibility; give workspace= and feasible= in the marker, or "
                "read the positions after run()"
            )
        resolved = completed_from_scene(self.settings, scene, where)
        SCENE_DEFAULTS.put(self.settings, self.test_key, resolved)
        self.settings, self._grid = resolved, None
        if self._journal is not None:
            self._journal.resolve(resolved.to_json())

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """World bounds ``(xmin, xmax, ymin, ymax)`` of the cell."""
        return self.grid.cell_bounds(self.row, self.col)

    def attach_journal(self, journal: CellJournal | None) -> None:
        """Journal this cell's plan and rollouts as they finish (the plugin calls it)."""
        self._journal = journal

    def _drawn(self) -> list[Position]:
        if self._positions is None:
            feasible = self.settings.feasible
            first, end = self._k_range or (0, self.settings.k)
            self._positions = cell_positions(
                self.grid,
                self.row,
                self.col,
                end - first,
                self.draw_seed,
                None if feasible is None else self._checked(feasible),
                first_k=first,
            )
            if not self._positions and feasible is not None:
                self.rejected_by_feasible = True
        if self._journal is not None and not self._planned:
            self._planned = True
            self._journal.check_labels(self.labels)
            self._journal.plan(self.row, self.col, self._positions)
            self._reused = self._journal.reusable(self.row, self.col, self._positions)
        return self._positions

    @property
    def positions(self) -> list[Position]:
        """The cell's K seeded distractor positions (empty if no feasible point exists).

        With ``--pbs-resume``, only the positions whose rollout is not journaled yet: the
        journaled ones are merged into the cell's records.
        """
        return [p for p in self._drawn() if p.k not in self._reused]

    def _checked(self, feasible: Callable[[float, float], object]) -> Feasibility:
        """``feasible`` that must answer a bool (``"no"`` or NaN would count as feasible)."""

        def check(x: float, y: float) -> bool:
            answer = feasible(x, y)
            if isinstance(answer, bool) or type(answer).__name__ == "bool_":
                return bool(answer)
            raise PbsInputError(
                f"feasible= of {self.test_key} returned {answer!r} for ({x:.4f}, {y:.4f}) in "
                f"cell r{self.row}c{self.col}: it must return True or False"
            )

        return check

    @property
    def feasible(self) -> bool:
        """False when the scene admits no distractor placement in the cell."""
        if self.settings.strategy != "uniform":
            return self._feasible_cell
        return bool(self._drawn())

    @property
    def distractor_present(self) -> bool:
        """False in the control arm: run the rollout with the distractor removed."""
        return self.arm != "control"

    def label(self, **labels: object) -> None:
        """Attach ``scene=...``, ``policy=...``, ``instruction=...`` to the test's report.

        ``scene`` may be the scene object itself (anything with ``top_view`` and
        ``top_view_extent``): the reports then draw that very scene's top view, rendered here on
        the worker, and its ``name`` is the label.
        """
        scene = labels.get("scene")
        if scene is not None and not isinstance(scene, str) and hasattr(scene, "top_view"):
            self._scene = scene
            labels["scene"] = getattr(scene, "name", type(scene).__name__)
            instruction = getattr(scene, "instruction", None)
            if "instruction" not in labels and instruction:
                labels["instruction"] = instruction
        self.labels.update({key: str(value) for key, value in labels.items()})

    @property
    def records(self) -> list[RolloutRecord]:
        """Outcomes recorded so far (with ``--pbs-resume``, the reused journaled ones first)."""
        return self._merged()

    def _merged(self) -> list[RolloutRecord]:
        fresh = {r.k for r in self._records}
        reused = [r for k, r in sorted(self._reused.items()) if k not in fresh]
        return reused + self._records

    def record(self, position: Position | object, failed: bool, **extra: object) -> RolloutRecord:
        """Record the outcome of the rollout run from ``position``.

        Parameters
        ----------
        position
            A :class:`Position` from :attr:`positions` (or any object with ``x`` and ``y``;
            ``seed`` and ``k`` are taken when present).
        failed
            Whether the rollout failed.
        **extra
            JSON-serialisable fields stored with the rollout. ``error="message"`` marks an
            error outcome (excluded from the statistics, listed in the report);
            ``steps=n`` the control steps run.
        """
        where = f"pbs_cell.record() in {self.test_key}[r{self.row}c{self.col}]"
        x, y, failed = self._checked_outcome(position, failed, where)
        error = extra.pop("error", None)
        steps = checked_steps(extra.pop("steps", None), where)
        self._check_position(position, x, y, where)
        try:
            json.dumps(extra, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise PbsInputError(
                f"{where}: extra fields must be JSON-serialisable ({exc})"
            ) from None
        record = RolloutRecord(
            x=x,
            y=y,
            failed=failed,
            seed=getattr(position, "seed", None),
            cell=(self.row, self.col),
            k=getattr(position, "k", None),
            error=None if error is None else str(error),
            steps=steps,
            extra={**extra, "stage": self.stage} if self.stage else extra,
        )
        self._records.append(record)
        if record.k is not None:
            self._recorded_k.add(record.k)
        self._recorded_xy.add((record.x, record.y))
        if self._journal is not None:
            self._journal.check_labels(self.labels)
            self._journal.append(record, self.labels)
        return record

    def _checked_outcome(
        self, position: Position | object, failed: object, where: str
    ) -> tuple[float, float, bool]:
        """``(x, y, failed)`` of a :meth:`record` call, or a usage error saying what is wrong."""
        x, y = getattr(position, "x", None), getattr(position, "y", None)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (x, y)):
            raise PbsInputError(f"{where}: position must have finite x and y, got {position!r}")
        if not isinstance(failed, bool):
            if type(failed).__name__ in ("bool_", "bool") or failed in (0, 1):
                failed = bool(failed)
            else:
                raise PbsInputError(f"{where}: failed must be a bool, got {failed!r}")
        if self._closed:
            raise PbsInputError(
                f"{where}: called after the test ended (in a fixture teardown?): the cell's "
                "outcomes were already sent; record inside the test body"
            )
        return float(x), float(y), bool(failed)  # type: ignore[arg-type]

    def _record_result(self, position: Position, result: RolloutResult) -> None:
        """Record one rollout of :meth:`run` (an error outcome with its message)."""
        if result.error is not None:
            self.record(position, failed=False, error=result.error, steps=result.steps)
        else:
            self.record(position, failed=result.failed, steps=result.steps)

    def run(
        self,
        scene: Callable[[], Scene],
        policy: Callable[[], Policy | BatchedPolicy],
        *,
        horizon: int | None = None,
        batch: int | None = None,
    ) -> list[RolloutResult]:
        """Run a rollout from every position of the cell and record each outcome.

        Parameters
        ----------
        scene, policy
            Picklable zero-argument factories, e.g. ``functools.partial(load_scene,
            "tabletop")`` and ``functools.partial(load_policy, PATH, num_threads=1)``. Each
            worker process builds them once and reuses them across cells and tests (equal
            factories share; see :class:`~pytest_pbs.run.rollout.FactoryCache`). The policy may be
            plain (``reset`` / ``select_action``) or batched (``reset_slot`` /
            ``select_actions``); at B > 1 a plain one is made once more per slot.
            In a test with ``factors=`` the scene factory is called with the item's levels as
            keyword arguments (``scene(**pbs_cell.factors)``), so every level combination
            has scenes of its own; a factory that takes none of them is refused up front.
        horizon
            Maximum control steps per rollout; default the scene's ``horizon``.
        batch
            Rollouts stepped in lockstep (B); default ``--pbs-batch`` / ``pbs_batch`` / the
            marker's ``batch=`` (1). Outcomes do not depend on it.

        Returns
        -------
        list of RolloutResult
            One per position, in the order of :attr:`positions`; each is recorded (and
            journaled) as it finishes (an error outcome with its message and steps). In the
            control arm of ``--pbs-control`` the rollouts run with the distractor removed,
            same seeds.

        Raises
        ------
        PbsUsageError
            If a factory is not a picklable zero-argument callable (a built scene or policy,
            a lambda), or ``batch`` is not an integer >= 1: the same in every cell, so the
            plugin says it once for the session.
        PbsInputError
            If the policy does not fit the scene's observations.
        """
        where = f"pbs_cell.run() in {self.test_key}[r{self.row}c{self.col}]"
        scene = levelled(scene, self.factors, where)
        size = self.settings.batch if batch is None else batch
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise PbsUsageError(f"{where}: batch must be an integer >= 1, got {size!r}")
        if self.executor is not None:
            return self._run_on_executor(where, scene, policy, horizon, size)
        return self._run_here(where, scene, policy, horizon, size)

    def _run_here(
        self,
        where: str,
        scene: Callable[[], Scene],
        policy: Callable[[], Policy | BatchedPolicy],
        horizon: int | None,
        size: int,
    ) -> list[RolloutResult]:
        """:meth:`run` in this process: ``size`` slots, each rollout recorded as it ends."""
        from pytest_pbs.run.rollout import rollout_jobs, run_rollouts

        base = self._built(where, scene, policy)
        positions = self.positions
        if not positions:
            return []
        slots = max(1, min(size, len(positions)))
        assert self.cache is not None
        try:
            running = self.cache.policy(policy, slots)
            scenes = self.cache.scenes(scene, slots)
        except PbsInputError as exc:
            raise PbsUsageError(f"{where}: {exc}") from None
        self.cache.check(base, scenes[0])
        jobs = rollout_jobs(positions, distractor=self.distractor_present)
        first = len(self._records)
        results = run_rollouts(
            scenes,
            running,
            jobs,
            horizon,
            on_result=lambda index, result: self._record_result(positions[index], result),
        )
        # at B > 1 rollouts end in any order: the records keep the positions' order
        order: dict[int | None, int] = {p.k: i for i, p in enumerate(positions)}
        self._records[first:] = sorted(self._records[first:], key=lambda r: order.get(r.k, -1))
        return results

    def _built(
        self, where: str, scene: Callable[[], Scene], policy: Callable[[], Policy | BatchedPolicy]
    ) -> Policy | BatchedPolicy:
        """The policy instance of :meth:`run` (built first) and the labels of its first scene."""
        from pytest_pbs.run.rollout import FactoryCache

        if self.cache is None:
            self.cache = FactoryCache()
        try:
            # The policy first: torch's compiler stack (triton) crashes when it is first
            # imported after Mesa's software renderer has started in the process.
            base = self.cache.policy(policy, 1)  # the instance itself, not a per-slot wrapper
            first = self.cache.scenes(scene, 1)[0]
        except PbsInputError as exc:
            raise PbsUsageError(f"{where}: {exc}") from None
        self._take_scene_defaults(first, where)
        self.cache.check(base, first)
        if "scene" not in self.labels:
            self.label(scene=first)
        if "policy" not in self.labels:
            self.label(policy=getattr(base, "path", None) or type(base).__name__)
        return base

    def work(self) -> CellWork:
        """This cell's rollouts as an executor takes them (one job per position)."""
        from pytest_pbs.run.executors import CellWork
        from pytest_pbs.run.rollout import rollout_jobs

        jobs = rollout_jobs(self.positions, distractor=self.distractor_present)
        return CellWork(self.test_key, self.row, self.col, self.arm, tuple(jobs))

    def _unjournaled(self, work: CellWork) -> CellWork:
        """``work`` (another cell item's) without the rollouts ``--pbs-resume`` reuses: that
        item will not run them again, so neither may the executor."""
        import dataclasses

        if self._journal is None:
            return work
        done = self._journal.journaled_seeds(work.row, work.col, work.arm)
        return dataclasses.replace(work, jobs=tuple(j for j in work.jobs if j.seed not in done))

    def _run_on_executor(
        self,
        where: str,
        scene: Callable[[], Scene],
        policy: Callable[[], Policy | BatchedPolicy],
        horizon: int | None,
        size: int,
    ) -> list[RolloutResult]:
        """:meth:`run` through ``self.executor``: the first cell of a test submits them all."""
        from pytest_pbs.run.rollout import factory_key

        assert self.executor is not None
        try:
            factory_key(scene, "scene=")
            factory_key(policy, "policy=")
            if self.settings.from_scene:  # the scene's workspace is needed to plan the cells
                from pytest_pbs.run.rollout import FactoryCache

                self.cache = self.cache or FactoryCache()
                self._take_scene_defaults(self.cache.scenes(scene, 1)[0], where)
        except PbsInputError as exc:
            raise PbsUsageError(f"{where}: {exc}") from None
        work = self.work()
        planned = self.plan or (lambda key: [work])

        def plan(key: str) -> list[CellWork]:
            return [self._unjournaled(w) for w in planned(key)]

        try:
            outcome = self.executor.run_cell(work, scene, policy, horizon, size, plan)
        except PbsInputError as exc:
            raise PbsUsageError(f"{where}: {exc}") from None
        got = outcome.labels
        if "scene" not in self.labels and "scene" in got:
            self.labels["scene"] = got["scene"]
            if "instruction" not in self.labels and "instruction" in got:
                self.labels["instruction"] = got["instruction"]
        if "policy" not in self.labels and "policy" in got:
            self.labels["policy"] = got["policy"]
        if outcome.top_view is not None:
            self._top_view_json = outcome.top_view
        for position, result in zip(self.positions, outcome.results, strict=True):
            self._record_result(position, result)
        return outcome.results

    def _check_position(self, position: object, x: float, y: float, where: str) -> None:
        """Refuse a position from another cell, outside this one, or recorded twice."""
        row, col = getattr(position, "row", None), getattr(position, "col", None)
        if isinstance(position, Position) and (row, col) != (self.row, self.col):
            raise PbsInputError(
                f"{where}: position {position.k} of cell r{row}c{col} recorded in cell "
                f"r{self.row}c{self.col}; record the positions of this cell's pbs_cell.positions"
            )
        x0, x1, y0, y1 = self.bounds
        slack = 1e-9 * max(1.0, abs(x1 - x0), abs(y1 - y0))
        if not (x0 - slack <= x <= x1 + slack and y0 - slack <= y <= y1 + slack):
            raise PbsInputError(
                f"{where}: position ({x:.4f}, {y:.4f}) lies outside the cell "
                f"[{x0:.4f}, {x1:.4f}] x [{y0:.4f}, {y1:.4f}]"
            )
        k = getattr(position, "k", None)
        if k is not None and k in self._recorded_k:
            raise PbsInputError(f"{where}: position {k} recorded twice")
        if (x, y) in self._recorded_xy:
            raise PbsInputError(f"{where}: position ({x}, {y}) recorded twice")
        limit = max(self.settings.k, len(self._positions or ()))
        if len(self._records) >= limit:
            raise PbsInputError(
                f"{where}: more than {limit} rollouts recorded in one cell (K = {self.settings.k})"
            )

    def close(self) -> None:
        """No more records: the payload was sent (a later :meth:`record` raises)."""
        self._closed = True

    def payload(self, *, with_top_view: bool = False, n_demos: int = DEFAULT_DEMOS) -> CellPayload:
        """What travels from the worker to the controller in the test report.

        Parameters
        ----------
        with_top_view
            Render and include the labelled scene's top view (the plugin asks once per worker
            and test).
        n_demos
            Demos the manifest may ask for: the cell's demo draws cover that many.
        """
        top_view: TopViewJson | None = None
        if with_top_view and self._scene is not None:
            try:
                top_view = TopView.from_scene(self._scene, TOP_VIEW_SIZE, fresh=True).to_json()
            except Exception:  # a scene that cannot render: the report draws a plain canvas
                top_view = None
        elif with_top_view:
            top_view = self._top_view_json  # rendered by the executor's actor
        draws: list[list[float] | None] | None = None
        if self.arm == "distractor" and not self.rejected_by_feasible:
            feasible = self.settings.feasible
            try:
                draws = [
                    None if p is None else [p.x, p.y, float(p.seed)]
                    for p in demo_draws(
                        self.grid,
                        self.row,
                        self.col,
                        self.draw_seed,
                        None if feasible is None else self._checked(feasible),
                        n_demos,
                    )
                ]
            except Exception:  # feasible= raised: the manifest leaves the cell out
                draws = [None]
        levels: dict[str, object] = (
            {"levels": dict(self.factors), "factor_group": self.factor_group}
            if self.factors
            else {}
        )
        return levels | {  # type: ignore[return-value]
            "key": self.test_key,
            "row": self.row,
            "col": self.col,
            "settings": self.settings.to_json(),
            "arm": self.arm,
            "stage": self.stage,
            "labels": dict(self.labels),
            # a test that never drew its positions says nothing about feasibility
            "feasible": self.feasible if self._positions is not None else True,
            "rejected_by_feasible": self.rejected_by_feasible,
            "records": [r.to_json() for r in self._merged()],
            "top_view": top_view,
            "demo_draws": draws,
            "early_stage": self.early_stage,
        }
