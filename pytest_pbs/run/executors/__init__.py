"""Executors: who runs the rollouts of :meth:`PbsCell.run <pytest_pbs.run.cell.PbsCell.run>`.

The default (``--pbs-executor=process``) runs a cell's rollouts in the pytest process that
runs its item (the xdist worker under ``-n N``). Another executor takes the work of a whole
test at once: when the first pbs item of a test calls ``run``, every cell of that test is
submitted (positions and seeds are a pure function of the settings, the cell and k), and
each item then only collects its own cell's outcomes. The protocol is "submit all positions
of all cells of a test, then collect per cell"; :mod:`pytest_pbs.run.executors.ray_executor`
implements it on Ray actors.

Nothing here imports Ray; :func:`executor_settings` only validates the options.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from pytest_pbs.errors import PbsInputError

if TYPE_CHECKING:
    from pytest_pbs.core.interfaces import BatchedPolicy, Policy, Scene
    from pytest_pbs.core.topview import TopViewJson
    from pytest_pbs.run.rollout import RolloutJob, RolloutResult

__all__ = [
    "EXECUTORS",
    "CellOutcome",
    "CellWork",
    "Executor",
    "ExecutorSettings",
    "executor_settings",
]

#: The executors ``--pbs-executor`` accepts.
EXECUTORS = ("process", "ray")


@dataclass(frozen=True)
class CellWork:
    """The rollouts of one cell item, as submitted to an executor.

    Attributes
    ----------
    test_key : str
        The pbs test (node id without the cell parameter).
    row, col : int
        The cell.
    arm : str
        ``"distractor"`` or ``"control"`` (jobs then have no distractor position).
    jobs : tuple of RolloutJob
        One per position, in the order of the cell's positions.
    """

    test_key: str
    row: int
    col: int
    arm: str
    jobs: tuple[RolloutJob, ...]

    @property
    def cell_id(self) -> tuple[str, int, int, str]:
        """``(test_key, row, col, arm)``: the item this work belongs to."""
        return (self.test_key, self.row, self.col, self.arm)


@dataclass(frozen=True)
class CellOutcome:
    """What an executor hands back for one cell.

    Attributes
    ----------
    results : list of RolloutResult
        One per job, in the order of the jobs. A rollout whose runner was lost more often
        than the retry limit allows is an error outcome naming the reason.
    labels : dict of str to str
        ``scene``, ``instruction`` and ``policy`` labels of the objects the factories built.
    top_view : dict or None
        The scene's top view (:class:`~pytest_pbs.core.topview.TopViewJson`), rendered where
        the scene was built.
    """

    results: list[RolloutResult]
    labels: dict[str, str]
    top_view: TopViewJson | None


class Executor(Protocol):
    """Runs the rollouts of whole tests: submit every cell of a test, collect one cell.

    ``run_cell`` is called by the item of ``work``; on the first call for a test (and a pair
    of factories) the executor asks ``plan(test_key)`` for the work of every cell of that
    test and submits it all, so that later items find their outcomes done or running.
    """

    def run_cell(
        self,
        work: CellWork,
        scene: Callable[[], Scene],
        policy: Callable[[], Policy | BatchedPolicy],
        horizon: int | None,
        batch: int,
        plan: Callable[[str], Sequence[CellWork]],
    ) -> CellOutcome:
        """The outcomes of ``work`` (submitting its test's other cells on first use)."""
        ...

    def close(self) -> None:
        """Stop the runners and release the cluster."""
        ...


@dataclass(frozen=True)
class ExecutorSettings:
    """Session-wide executor options, validated.

    Attributes
    ----------
    name : str
        ``"process"`` or ``"ray"``.
    ray_address : str
        ``"local"``, ``"auto"`` or ``ray://HOST:PORT`` (any address ``ray.init`` accepts).
    ray_cpus, ray_gpus : float
        Resources each rollout actor reserves.
    ray_actors : int or None
        Actors to start; None: as many as the cluster's resources fit.
    max_retries : int
        Times a cell's rollouts are resubmitted after their actor or node died.
    """

    name: str = "process"
    ray_address: str = "local"
    ray_cpus: float = 1.0
    ray_gpus: float = 0.0
    ray_actors: int | None = None
    max_retries: int = 3


def _resource(value: object, where: str, name: str, positive: bool) -> float:
    try:
        number = float(str(value).strip())
    except ValueError:
        number = math.nan
    if not (math.isfinite(number) and (number > 0 if positive else number >= 0)):
        bound = "> 0" if positive else ">= 0"
        raise PbsInputError(
            f"invalid {name} {value!r} from {where}: must be a number {bound} "
            "(fractions allowed, e.g. 0.5)"
        )
    return number


def executor_settings(raw: Mapping[str, tuple[object, str]]) -> ExecutorSettings:
    """Validate the executor options.

    Parameters
    ----------
    raw
        ``name -> (value, where)`` for ``executor``, ``ray_address``, ``ray_cpus``,
        ``ray_gpus`` and ``ray_actors``; a value of None or ``""`` takes the default.
        ``where`` names the source in error messages (``"command-line option
        --pbs-ray-cpus"``).

    Returns
    -------
    ExecutorSettings

    Raises
    ------
    PbsInputError
        For an unknown executor, an empty address, a negative or non-numeric resource, or a
        non-positive actor count; the message names the source.
    """
    settings = ExecutorSettings()

    def get(name: str) -> tuple[object, str] | None:
        value, where = raw.get(name, (None, ""))
        return None if value in (None, "") else (value, where)

    if (got := get("executor")) is not None:
        name = str(got[0]).strip().lower()
        if name not in EXECUTORS:
            raise PbsInputError(
                f"invalid executor {got[0]!r} from {got[1]}: choose one of " + ", ".join(EXECUTORS)
            )
        settings = dataclasses.replace(settings, name=name)
    if (got := get("ray_address")) is not None:
        settings = dataclasses.replace(settings, ray_address=str(got[0]).strip())
    if (got := get("ray_cpus")) is not None:
        cpus = _resource(got[0], got[1], "ray_cpus", True)
        settings = dataclasses.replace(settings, ray_cpus=cpus)
    if (got := get("ray_gpus")) is not None:
        gpus = _resource(got[0], got[1], "ray_gpus", False)
        settings = dataclasses.replace(settings, ray_gpus=gpus)
    if (got := get("ray_actors")) is not None:
        text = str(got[0]).strip()
        if not text.isdigit() or int(text) < 1:
            raise PbsInputError(
                f"invalid ray_actors {got[0]!r} from {got[1]}: must be an integer >= 1"
            )
        settings = dataclasses.replace(settings, ray_actors=int(text))
    return settings
