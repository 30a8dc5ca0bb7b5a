"""What a cell item sends from the worker to the controller: :class:`CellPayload`.

It lives in the core so that the session end (``pytest_pbs.results``) reads payloads without
importing the worker side (``pytest_pbs.run``) that makes them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NotRequired, TypedDict

from pytest_pbs.core.factors import Level
from pytest_pbs.core.topview import TopViewJson

__all__ = ["CellPayload", "control_ignored_warning"]


class CellPayload(TypedDict):
    """What one cell item sends from the worker to the controller (a plain, serialisable dict).

    Attributes
    ----------
    key : str
        Test id without the cell parameter.
    row, col : int
        The cell.
    settings : dict
        :meth:`PbsSettings.to_json` of the test.
    arm : str
        ``"distractor"`` or ``"control"``.
    stage : int
        Stage of a multi-stage search strategy.
    labels : dict
        ``scene``, ``policy``, ``instruction`` labels.
    feasible : bool
        False when the scene admits no distractor placement in the cell.
    records : list of dict
        :meth:`RolloutRecord.to_json` of every rollout.
    top_view : TopViewJson or None
        The scene's top view, rendered by the worker from the scene the test used (sent once
        per worker and test).
    demo_draws : list or None
        The cell's demo-position draws for the manifest (``[x, y, seed]`` or ``None`` per draw
        index), checked with the test's own ``feasible=`` on the worker.
    rejected_by_feasible : bool
        The test's ``feasible=`` rejected every draw of the cell.
    early_stage : int
        Stage of ``--pbs-early-stop`` within this run (0 without early stop).
    levels : dict, optional
        The item's factor levels (only for a test with ``factors=``).
    factor_group : str, optional
        The test key without the level part: the keys of one group are its level combinations.
    """

    key: str
    row: int
    col: int
    settings: dict[str, object]
    arm: str
    stage: int
    labels: dict[str, str]
    feasible: bool
    records: list[dict[str, object]]
    top_view: TopViewJson | None
    demo_draws: list[list[float] | None] | None
    rejected_by_feasible: bool
    early_stage: int
    levels: NotRequired[dict[str, Level]]
    factor_group: NotRequired[str]


def control_ignored_warning(
    key: str,
    treatment: Mapping[tuple[int, int], CellPayload],
    control: Mapping[tuple[int, int], CellPayload],
) -> str | None:
    """A warning when the control arm repeats the treatment arm rollout by rollout.

    The control arm of ``--pbs-control`` runs the same seeds with the distractor removed
    (``pbs_cell.distractor_present`` is False; :meth:`PbsCell.run` removes it itself). A test
    that loops over positions and ignores the flag runs the distractor in both arms, and its
    "control" is a copy: every rollout with the same outcome, error and steps.

    Parameters
    ----------
    key
        The test.
    treatment, control
        The two arms' payloads by cell.

    Returns
    -------
    str or None
        The warning, or None when the arms differ somewhere (or there is no control arm).
    """

    def rollouts(payload: CellPayload) -> list[tuple[object, ...]]:
        return sorted(
            (r.get("k"), r.get("seed"), r.get("failed"), r.get("error"), r.get("steps"))
            for r in payload["records"]
        )

    compared = 0
    for cell, payload in control.items():
        other = treatment.get(cell)
        if other is None:
            continue
        mine, theirs = rollouts(payload), rollouts(other)
        if mine != theirs:
            return None
        compared += len(mine)
    if compared == 0:
        return None
    return (
        f"pytest-pbs: the control arm of {key} repeats the distractor arm rollout by rollout "
        f"({compared} rollouts, same outcomes and steps): the test seems to ignore "
        "pbs_cell.distractor_present, so both arms ran with the distractor; remove it when "
        "the flag is False, or let pbs_cell.run(scene=..., policy=...) run the rollouts"
    )
