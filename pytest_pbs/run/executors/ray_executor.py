"""``--pbs-executor=ray``: the rollouts of every cell of a test on a pool of Ray actors.

Each actor (:class:`RolloutActor`) reserves ``--pbs-ray-cpus`` CPUs and ``--pbs-ray-gpus``
GPUs, builds the scene (B of them at ``--pbs-batch=B``) and the policy from the test's
factories once, keeps them in its own :class:`~pytest_pbs.run.rollout.FactoryCache`, and runs
one cell's jobs per call with :func:`~pytest_pbs.run.rollout.run_rollouts`: the very call a
pytest process makes under ``-n 0`` or ``-n 2``, so the outcomes are the same rollout by
rollout.

:class:`RayExecutor` lives in the pytest process. The first item of a test that calls
``pbs_cell.run`` submits every cell of the test; a dispatcher thread hands the queued cells
to idle actors one at a time (so the pool balances itself and no item waits for another
item's barrier), and each item waits only for its own cell. An actor that dies (its process
or its node) loses its cell: the cell is queued again for the other actors, at most
``max_retries`` times, then its rollouts become error outcomes naming the reasons (never
failures, never dropped).

Ray is imported only here, and only when this executor is chosen.
"""

from __future__ import annotations

import contextlib
import math
import os
import pickle
import socket
import sys
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.run.executors import CellOutcome, CellWork, ExecutorSettings
from pytest_pbs.run.rollout import FactoryCache, RolloutJob, RolloutResult, factory_key

if TYPE_CHECKING:
    from pytest_pbs.core.interfaces import BatchedPolicy, Policy, Scene
    from pytest_pbs.core.topview import TopViewJson

__all__ = ["LOOPBACK_ENV", "RayExecutor", "RolloutActor", "import_ray"]

#: Ray resolves ``127.0.0.1`` given as a node address to the machine's own network address
#: unless this variable is ``0`` (its single-machine switch): ``local`` sets it, so the
#: cluster it starts talks over the loopback interface only.
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
#: Seconds the dispatcher waits for a result before looking at its queue again.
_POLL = 0.05


def import_ray() -> Any:
    """``import ray``, or a :class:`~pytest_pbs.errors.PbsMissingExtraError` naming the extra."""
    try:
        import ray
    except ImportError:
        raise PbsMissingExtraError("ray (for --pbs-executor=ray)", "ray") from None
    return ray


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else repr(exc)}"


class RolloutActor:
    """One Ray actor: builds scenes and policies from factories once, runs cells' jobs.

    Made remote by :class:`RayExecutor` (``ray.remote(RolloutActor)``); a plain class, so it
    can also be driven in-process.
    """

    def __init__(self) -> None:
        self.cache = FactoryCache()

    def where(self) -> str:
        """``host:pid`` of the actor's process."""
        return f"{socket.gethostname()}:{os.getpid()}"

    def run(
        self,
        scene_pickle: bytes,
        policy_pickle: bytes,
        jobs: Sequence[RolloutJob],
        horizon: int | None,
        batch: int,
        want_view: bool,
        paths: Sequence[str] = (),
    ) -> CellOutcome:
        """Run one cell's ``jobs`` ``batch`` at a time, as :meth:`PbsCell.run` does in-process.

        Parameters
        ----------
        scene_pickle, policy_pickle
            The factories' pickles (by reference: unpickled here, once ``paths`` are on
            ``sys.path``, so the test's own modules import).
        jobs, horizon, batch
            As for :func:`~pytest_pbs.run.rollout.run_rollouts` with ``batch`` scenes.
        want_view
            Render the scene's top view too.
        paths
            The driver's ``sys.path`` entries of the test code.

        Returns
        -------
        CellOutcome
            The results, the scene's and policy's labels, and (``want_view``) the scene's
            top view.
        """
        from pytest_pbs.core.defaults import TOP_VIEW_SIZE
        from pytest_pbs.core.topview import TopView
        from pytest_pbs.run.rollout import run_rollouts

        for path in paths:
            if path not in sys.path:
                sys.path.append(path)
        scene = pickle.loads(scene_pickle)
        policy = pickle.loads(policy_pickle)
        slots = max(1, min(batch, len(jobs)))
        scenes = self.cache.scenes(scene, slots)
        running = self.cache.policy(policy, slots)
        base = self.cache.policy(policy, 1)
        self.cache.check(base, scenes[0])
        first = scenes[0]
        labels = {"scene": str(getattr(first, "name", type(first).__name__))}
        instruction = getattr(first, "instruction", None)
        if instruction:
            labels["instruction"] = str(instruction)
        labels["policy"] = str(getattr(base, "path", None) or type(base).__name__)
        results = run_rollouts(scenes, running, list(jobs), horizon) if jobs else []
        view: TopViewJson | None = None
        if want_view and hasattr(first, "top_view"):
            view = TopView.from_scene(first, TOP_VIEW_SIZE, fresh=True).to_json()
        return CellOutcome(results, labels, view)

    def close(self) -> None:
        """Close every scene and policy the actor built."""
        self.cache.close()


@dataclass(eq=False)
class _Task:
    """One cell's work on its way through the pool (mutable; guarded by the executor's lock)."""

    work: CellWork
    scene: bytes
    policy: bytes
    horizon: int | None
    batch: int
    want_view: bool
    paths: tuple[str, ...]
    lost: list[str] = field(default_factory=list)
    outcome: CellOutcome | None = None
    error: BaseException | None = None
    done: threading.Event = field(default_factory=threading.Event)


def _lost_outcome(task: _Task, reason: str) -> CellOutcome:
    """Error outcomes for every job of ``task`` (its runners were lost)."""
    results = [
        RolloutResult(
            failed=False,
            success=False,
            steps=0,
            error=reason,
            wall_time=0.0,
            sim_time=0.0,
            policy_time=0.0,
            render_time=None,
            x=None if job.xy is None else job.xy[0],
            y=None if job.xy is None else job.xy[1],
            seed=job.seed,
        )
        for job in task.work.jobs
    ]
    return CellOutcome(results, {}, None)


class RayExecutor:
    """Runs whole tests' cells on Ray actors (the :class:`~pytest_pbs.run.executors.Executor`
    protocol).

    Parameters
    ----------
    settings
        The executor options (address, per-actor resources, actor count, retry limit).
    temp_dir
        Ray's session files for ``local`` (logs, sockets); default ``$RAY_TMPDIR`` or
        Ray's own.
    local_paths
        Directories of the user's test code (the rootdir): the entries of ``sys.path`` inside
        them go with every call, so the actors import the test's own modules (factories are
        pickled by reference). A cluster on other machines needs the same code at the same
        paths (or a Ray ``runtime_env`` with a ``working_dir``).

    Raises
    ------
    PbsMissingExtraError
        If Ray is not installed.
    PbsInputError
        If the cluster cannot be reached (the message names the address), or it has not
        enough CPUs or GPUs for one actor.
    """

    def __init__(
        self,
        settings: ExecutorSettings,
        temp_dir: Path | None = None,
        local_paths: Sequence[Path] = (),
    ) -> None:
        self.settings = settings
        self._local_paths = [p.resolve() for p in local_paths]
        if settings.ray_address == "local":
            os.environ.setdefault(LOOPBACK_ENV, "0")
        ray = self.ray = import_ray()
        self._owns_ray = False
        self._connect(temp_dir)
        try:
            n_actors = self._actor_count()
        except PbsInputError:
            self._disconnect()
            raise
        remote = ray.remote(RolloutActor).options(
            num_cpus=settings.ray_cpus,
            num_gpus=settings.ray_gpus,
            max_restarts=0,
            max_concurrency=1,
        )
        self.actors: list[Any] = [remote.remote() for _ in range(n_actors)]
        #: Reasons of the actors lost so far (one line each).
        self.lost: list[str] = []
        #: Cells resubmitted after their actor was lost.
        self.retried = 0
        self._idle: deque[Any] = deque(self.actors)
        self._queue: deque[_Task] = deque()
        self._inflight: dict[Any, tuple[_Task, Any]] = {}
        self._tasks: dict[tuple[object, ...], _Task] = {}
        self._submitted: set[tuple[object, ...]] = set()
        self._cond = threading.Condition()
        self._stop = False
        self._broken: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="pbs-ray-dispatch", daemon=True)
        self._thread.start()

    # -- the cluster -----------------------------------------------------------------------

    def _connect(self, temp_dir: Path | None) -> None:
        ray, address = self.ray, self.settings.ray_address
        options: dict[str, Any] = {
            "namespace": "pytest-pbs",
            "log_to_driver": False,
            "ignore_reinit_error": True,
        }
        if ray.is_initialized():
            return
        if address == "local":
            folder = temp_dir
            if folder is None and os.environ.get("RAY_TMPDIR"):
                folder = Path(os.environ["RAY_TMPDIR"])
            if folder is not None:
                folder.mkdir(parents=True, exist_ok=True)
                options["_temp_dir"] = str(folder.resolve())
            options.update(
                num_cpus=os.cpu_count() or 1,
                _node_ip_address="127.0.0.1",
                include_dashboard=False,
            )
        else:
            options["address"] = address
        try:
            ray.init(**options)
        except Exception as exc:
            raise PbsInputError(
                f"cannot reach the Ray cluster at {address!r} (from --pbs-ray-address): "
                f"{_describe(exc)}; start one with 'ray start --head' (then "
                "--pbs-ray-address=auto), give its ray://HOST:PORT, or use "
                "--pbs-ray-address=local"
            ) from None
        self._owns_ray = True

    def _actor_count(self) -> int:
        settings = self.settings
        resources = self.ray.cluster_resources()
        cpus, gpus = float(resources.get("CPU", 0.0)), float(resources.get("GPU", 0.0))
        fit = math.floor(cpus / settings.ray_cpus + 1e-9)
        if settings.ray_gpus > 0:
            fit = min(fit, math.floor(gpus / settings.ray_gpus + 1e-9))
        if settings.ray_actors is not None:
            return settings.ray_actors
        if fit < 1:
            raise PbsInputError(
                f"the Ray cluster at {settings.ray_address!r} has {cpus:g} CPUs and {gpus:g} "
                f"GPUs: not enough for one actor of --pbs-ray-cpus={settings.ray_cpus:g} "
                f"--pbs-ray-gpus={settings.ray_gpus:g}; lower them or add nodes"
            )
        return fit

    def _disconnect(self) -> None:
        if self._owns_ray:
            with contextlib.suppress(Exception):
                self.ray.shutdown()
            self._owns_ray = False

    def close(self) -> None:
        """Stop the dispatcher, end the actors and leave (or stop) the cluster."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout=10)
        for actor in self.actors:
            with contextlib.suppress(Exception):
                self.ray.kill(actor, no_restart=True)
        self._disconnect()

    # -- submitting and collecting ---------------------------------------------------------

    def _paths(self) -> tuple[str, ...]:
        """The entries of ``sys.path`` inside the test code's folders."""
        found = []
        for entry in dict.fromkeys(sys.path):
            if not entry or not Path(entry).is_dir():
                continue
            path = Path(entry).resolve()
            if any(path.is_relative_to(root) for root in self._local_paths):
                found.append(str(path))
        return tuple(found)

    def run_cell(
        self,
        work: CellWork,
        scene: Callable[[], Scene],
        policy: Callable[[], Policy | BatchedPolicy],
        horizon: int | None,
        batch: int,
        plan: Callable[[str], Sequence[CellWork]],
    ) -> CellOutcome:
        """The outcomes of ``work``; the first call for a test submits all of its cells.

        Parameters
        ----------
        work
            The calling item's cell.
        scene, policy
            The test's picklable factories.
        horizon, batch
            As for :meth:`PbsCell.run <pytest_pbs.run.cell.PbsCell.run>`.
        plan
            ``plan(test_key)``: the work of every cell item of the test, in run order.

        Returns
        -------
        CellOutcome

        Raises
        ------
        PbsInputError
            If a factory cannot be pickled, or the actor raised it (a policy that does not
            fit the scene).
        Exception
            Whatever else a factory or the runner raised on the actor.
        """
        scene_pickle = factory_key(scene, "scene=")
        policy_pickle = factory_key(policy, "policy=")
        signature = (work.test_key, scene_pickle, policy_pickle, horizon, batch)
        paths = self._paths()

        def task_of(item: CellWork, want_view: bool) -> _Task:
            return _Task(item, scene_pickle, policy_pickle, horizon, batch, want_view, paths)

        with self._cond:
            if self._broken is not None:
                raise self._broken
            if signature not in self._submitted:
                self._submitted.add(signature)
                self._submit_test(work, plan, signature, task_of)
            task = self._own_task(work, signature, task_of)
            self._cond.notify_all()
        task.done.wait()
        if task.error is not None:
            raise task.error
        assert task.outcome is not None
        return task.outcome

    def _submit_test(
        self,
        work: CellWork,
        plan: Callable[[str], Sequence[CellWork]],
        signature: tuple[object, ...],
        task_of: Callable[[CellWork, bool], _Task],
    ) -> None:
        """Queue every cell of ``work``'s test, ``work`` first (the lock is held)."""
        others = [w for w in plan(work.test_key) if w.cell_id != work.cell_id]
        for item in [work, *others]:
            key = (item.cell_id, signature)
            if key not in self._tasks:
                task = task_of(item, item is work)
                self._tasks[key] = task
                self._queue.append(task)

    def _own_task(
        self,
        work: CellWork,
        signature: tuple[object, ...],
        task_of: Callable[[CellWork, bool], _Task],
    ) -> _Task:
        """The task of ``work``, moved to the front of the queue if not started (the lock is
        held); a fresh one when the planned task's jobs are not this item's."""
        planned = self._tasks.pop((work.cell_id, signature), None)
        if planned is None or planned.work.jobs != work.jobs:
            task = task_of(work, True)
            self._queue.appendleft(task)
            return task
        if planned in self._queue:  # not started yet: this item waits for it, so next
            self._queue.remove(planned)
            self._queue.appendleft(planned)
        return planned

    # -- the dispatcher thread -------------------------------------------------------------

    def _finish(
        self, task: _Task, outcome: CellOutcome | None, error: BaseException | None
    ) -> None:
        task.outcome, task.error = outcome, error
        task.done.set()

    def _loop(self) -> None:
        try:
            self._dispatch()
        except BaseException as exc:  # never leave an item waiting for ever
            error = RuntimeError(f"the Ray executor's dispatcher stopped: {_describe(exc)}")
            with self._cond:
                self._broken = error
                pending = [*self._queue, *(task for task, _ in self._inflight.values())]
                self._queue.clear()
                self._inflight.clear()
            for task in pending:
                self._finish(task, None, error)

    def _dispatch(self) -> None:
        ray = self.ray
        while True:
            with self._cond:
                while True:
                    if self._stop:
                        return
                    while self._queue and self._idle:
                        self._send(self._queue.popleft(), self._idle.popleft())
                    if self._queue and not self._inflight:  # every actor is gone
                        reason = "; ".join(self.lost) or "none could be started"
                        while self._queue:
                            task = self._queue.popleft()
                            message = f"RayActorError: no Ray actor left ({reason})"
                            self._finish(task, _lost_outcome(task, message), None)
                    if self._inflight:
                        break
                    self._cond.wait()
                refs = list(self._inflight)
            ready, _ = ray.wait(refs, num_returns=1, timeout=_POLL)
            for ref in ready:
                self._collect(ref)

    def _send(self, task: _Task, actor: Any) -> None:
        ref = actor.run.remote(
            task.scene,
            task.policy,
            task.work.jobs,
            task.horizon,
            task.batch,
            task.want_view,
            task.paths,
        )
        self._inflight[ref] = (task, actor)

    def _collect(self, ref: Any) -> None:
        ray = self.ray
        exceptions = ray.exceptions
        with self._cond:
            task, actor = self._inflight.pop(ref)
        try:
            outcome = ray.get(ref)
        except exceptions.RayTaskError as exc:  # the actor's own code raised: the test's error
            cause = getattr(exc, "cause", None)
            with self._cond:
                self._idle.append(actor)
                self._finish(task, None, cause if isinstance(cause, BaseException) else exc)
                self._cond.notify_all()
            return
        except Exception as exc:  # the actor, its process or its node is gone
            reason = _describe(exc)
            with contextlib.suppress(Exception):
                ray.kill(actor, no_restart=True)
            with self._cond:
                self.lost.append(reason)
                task.lost.append(reason)
                if len(task.lost) > self.settings.max_retries:
                    message = (
                        f"RayActorError: rollouts lost {len(task.lost)} times, not retried again "
                        f"(limit {self.settings.max_retries}): " + " | ".join(task.lost)
                    )
                    self._finish(task, _lost_outcome(task, message), None)
                else:
                    self.retried += 1
                    self._queue.appendleft(task)
                self._cond.notify_all()
            return
        with self._cond:
            self._idle.append(actor)
            self._finish(task, outcome, None)
            self._cond.notify_all()
