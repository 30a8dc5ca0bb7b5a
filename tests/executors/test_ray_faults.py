"""Faults on a two-node loopback ``ray.cluster_utils.Cluster``: a node removed mid-run loses
its actor's cell, which is retried on the other node's actor; past the retry limit the
rollouts become error outcomes naming the reason. Never lost, never duplicated, never failures.
"""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path

import pytest
from synthetic_slow import SyntheticBatchedPolicy, SyntheticSlowScene

from pytest_pbs.core.seeding import cell_positions
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.run.executors import CellWork, ExecutorSettings
from pytest_pbs.run.rollout import rollout_jobs, run_rollouts

pytestmark = pytest.mark.slow

HERE = Path(__file__).resolve().parent
GRID = Grid(Workspace(0.0, 1.0, 0.0, 1.0), 3)
K = 3


def _works() -> list[CellWork]:
    works = []
    for row, col in GRID.cells():
        positions = cell_positions(GRID, row, col, K, 11, None)
        works.append(CellWork("t", row, col, "distractor", tuple(rollout_jobs(positions))))
    return works


def _expected(work: CellWork) -> list[tuple[object, ...]]:
    results = run_rollouts([SyntheticSlowScene()], SyntheticBatchedPolicy(), list(work.jobs))
    return [(r.seed, r.x, r.y, r.failed, r.steps) for r in results]


def _run_all(executor: object, works: list[CellWork], step_s: float, *, cut: object) -> dict:  # type: ignore[type-arg]
    """Collect every cell in order, calling ``cut()`` once the first cell is back."""
    scene = partial(SyntheticSlowScene, step_s)
    outcomes = {}
    for index, work in enumerate(works):
        outcomes[(work.row, work.col)] = executor.run_cell(  # type: ignore[attr-defined]
            work, scene, SyntheticBatchedPolicy, None, 1, lambda key: works
        )
        if index == 0:
            time.sleep(0.3)  # the other actor is inside a cell now
            cut()  # type: ignore[operator]
    return outcomes


def test_a_node_removed_mid_run_loses_nothing(ray_env: Path) -> None:
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    from pytest_pbs.run.executors.ray_executor import RayExecutor

    cluster = Cluster(
        initialize_head=True,
        head_node_args={"node_ip_address": "127.0.0.1", "num_cpus": 1, "include_dashboard": False},
    )
    worker = cluster.add_node(node_ip_address="127.0.0.1", num_cpus=1)
    works = _works()
    try:
        cluster.wait_for_nodes()
        # 1. the worker node goes away: its actor's cell is retried on the head node's actor
        settings = ExecutorSettings("ray", cluster.address, 1.0, 0.0, None, 3)
        executor = RayExecutor(settings, local_paths=[HERE])
        assert len(executor.actors) == 2
        hosts = ray.get([actor.where.remote() for actor in executor.actors])
        assert len(set(hosts)) == 2
        outcomes = _run_all(executor, works, 0.05, cut=lambda: cluster.remove_node(worker))
        assert executor.retried >= 1 and executor.lost, "the removed node's cell was not retried"
        for work in works:
            got = outcomes[(work.row, work.col)].results
            assert [(r.seed, r.x, r.y, r.failed, r.steps) for r in got] == _expected(work)
            assert all(r.error is None for r in got), "a retried rollout became an error"
        executor.close()

        # 2. retry limit 0 and the last actor killed: error outcomes that say why, none lost
        settings = ExecutorSettings("ray", cluster.address, 1.0, 0.0, None, 0)
        executor = RayExecutor(settings, local_paths=[HERE])
        assert len(executor.actors) == 1
        ray.get(executor.actors[0].where.remote())
        actor = executor.actors[0]
        outcomes = _run_all(executor, works, 0.05, cut=lambda: ray.kill(actor, no_restart=True))
        errors = [r for o in outcomes.values() for r in o.results if r.error is not None]
        done = [r for o in outcomes.values() for r in o.results if r.error is None]
        assert errors and done
        assert all(not r.failed for r in errors)
        reasons = {r.error.split(":")[0] + ":" + r.error.split(":")[1] for r in errors}  # type: ignore[union-attr]
        assert any("not retried again (limit 0)" in r.error for r in errors), reasons  # type: ignore[operator]
        assert any("no Ray actor left" in r.error for r in errors), reasons  # type: ignore[operator]
        for work in works:
            got = outcomes[(work.row, work.col)].results
            assert sorted(r.seed for r in got) == sorted(job.seed for job in work.jobs)
        executor.close()
    finally:
        ray.shutdown()
        cluster.shutdown()
