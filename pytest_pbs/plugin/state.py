"""``PbsState``: everything one pytest process of a pbs run holds, on one stash key.

Each process (the only one without xdist, else the controller and every worker) has exactly
one :class:`PbsState`, made in ``pytest_configure`` from its :class:`~pytest_pbs.plugin.config.
PbsConfig` and closed in ``pytest_unconfigure``. Its fields are the per-process caches and
handles the hooks share: resolved settings per test, stage plans, the baselines, the rollout
journal, the scenes and policies built by ``pbs_cell.run``'s factories, the executor.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from pytest_pbs.options import PbsSettings
from pytest_pbs.plugin.config import PbsConfig, is_worker, read_config

if TYPE_CHECKING:
    from pytest_pbs.plugin.executor import ExecutorStart
    from pytest_pbs.results.evaluation import Baseline
    from pytest_pbs.results.stages import StagePlan
    from pytest_pbs.run.cell import PbsCell
    from pytest_pbs.run.executors import Executor
    from pytest_pbs.run.journal import JournalContext
    from pytest_pbs.run.rollout import FactoryCache

__all__ = ["STATE", "PbsState", "open_state", "state_of"]


@dataclass
class PbsState:
    """One process's pbs state.

    Attributes
    ----------
    config : PbsConfig
        The run's options (the same object in every process).
    worker : str
        ``"main"``, or the xdist worker id (``"gw0"`` ...).
    settings : dict
        ``test definition -> PbsSettings``, resolved at collection.
    plans : dict
        ``test key -> StagePlan`` of a multi-stage search strategy (made on first use).
    baselines : dict or None
        ``test key -> Baseline`` of ``--pbs-baseline`` / ``--pbs-compare`` (read on first use).
    top_views_sent : set of str
        Test keys whose scene top view this process already sent to the controller.
    journal : JournalContext or None
        This process's rollout journal (None: not journaling).
    cells : dict
        ``node id -> PbsCell`` of the cell item running in this process.
    stems : dict
        ``report stem -> test key`` of the pbs tests collected so far (two tests must not
        share one).
    early_items : dict or None
        ``test key -> {stage: cells}`` of the early-stop items collected (made on first use).
    executor_start, executor
        The ``--pbs-executor`` starting in the background, and once started the executor.
    """

    config: PbsConfig
    worker: str = "main"
    settings: dict[str, PbsSettings] = field(default_factory=dict)
    plans: dict[str, StagePlan] = field(default_factory=dict)
    baselines: dict[str, Baseline] | None = None
    top_views_sent: set[str] = field(default_factory=set)
    journal: JournalContext | None = None
    cells: dict[str, PbsCell] = field(default_factory=dict)
    stems: dict[str, str] = field(default_factory=dict)
    early_items: dict[str, dict[int, set[tuple[int, int]]]] | None = None
    executor_start: ExecutorStart | None = None
    executor: Executor | None = None
    _factories: FactoryCache | None = None

    @property
    def is_worker(self) -> bool:
        """Whether this process is an xdist worker."""
        return self.worker != "main"

    @property
    def factories(self) -> FactoryCache:
        """This process's scenes and policies for ``pbs_cell.run`` (made on first use)."""
        if self._factories is None:
            from pytest_pbs.run.rollout import FactoryCache

            self._factories = FactoryCache()
        return self._factories

    def close(self) -> None:
        """Close the journal, the executor and the factories' products; remove the folders the
        controller made for the run."""
        if self.journal is not None:
            self.journal.close()
        config = self.config
        if not self.is_worker:
            if config.journal_is_temp and config.journal_root is not None:
                shutil.rmtree(config.journal_root, ignore_errors=True)
            shutil.rmtree(config.early_dir, ignore_errors=True)
        if self.executor_start is not None:
            self.executor_start.close()  # its actors, and the cluster it started
        if self._factories is not None:
            self._factories.close()  # the scenes' renderers and the policies they built


STATE = pytest.StashKey[PbsState]()


def state_of(config: pytest.Config) -> PbsState:
    """The process's :class:`PbsState` (made by ``pytest_configure``)."""
    return config.stash[STATE]


def open_state(config: pytest.Config) -> PbsState:
    """Read the options, apply the process-wide ones and open the journal.

    Raises
    ------
    PbsInputError
        For an invalid option, naming where it came from.
    """
    from pytest_pbs.core.lifetime import skip_collections_at_exit
    from pytest_pbs.policies.weights import ALLOW_PICKLE_ENV
    from pytest_pbs.run.deadline import set_default_timeout

    pbs = read_config(config)
    worker = str(config.workerinput["workerid"]) if is_worker(config) else "main"  # type: ignore[attr-defined]
    state = PbsState(pbs, worker)
    skip_collections_at_exit()
    set_default_timeout(pbs.options.rollout_timeout)
    if pbs.options.allow_pickle:
        os.environ[ALLOW_PICKLE_ENV] = "1"
    if pbs.journal_root is not None:
        from pytest_pbs.run.journal import JournalContext

        resume = pbs.options.resume
        state.journal = JournalContext(Path(pbs.journal_root), pbs.run_id, worker, resume)
    return state
