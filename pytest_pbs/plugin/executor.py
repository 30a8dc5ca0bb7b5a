"""The ``--pbs-executor=ray`` start: the cluster comes up in a thread while pytest collects.

:func:`start_executor` is called from ``pytest_configure`` of the process that runs the items;
``pytest_runtestloop`` waits for :meth:`ExecutorStart.result` before the first item, and
``pytest_unconfigure`` closes it. The Ray executor itself is
:class:`pytest_pbs.run.executors.ray_executor.RayExecutor`; Ray is imported only in the thread.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.plugin.config import ERROR_PREFIX
from pytest_pbs.run.executors import ExecutorSettings

if TYPE_CHECKING:
    from pytest_pbs.run.executors.ray_executor import RayExecutor

__all__ = ["ExecutorStart", "start_executor"]


class ExecutorStart:
    """Starts the executor of ``--pbs-executor`` in a thread, so that the cluster and its
    actors come up while pytest collects."""

    def __init__(self, config: pytest.Config, settings: ExecutorSettings) -> None:
        self.executor: RayExecutor | None = None
        self.error: BaseException | None = None
        temp = os.environ.get("RAY_TMPDIR") or str(config.rootpath / ".pbs" / "ray")
        self._args = (settings, Path(temp), [config.rootpath])
        self._ready = threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._start, name="pbs-executor-start", daemon=True)
        self._thread.start()

    def _start(self) -> None:
        from pytest_pbs.run.executors.ray_executor import RayExecutor

        settings, temp, roots = self._args
        try:
            self.executor = RayExecutor(settings, temp, local_paths=roots)
        except BaseException as exc:  # handed to the main thread in result()
            self.error = exc
            self._ready.set()
            return
        self._ready.set()
        # Ray's processes die with the thread that started them (PR_SET_PDEATHSIG): this
        # thread lives until the executor is closed.
        self._closed.wait()

    def close(self) -> None:
        """Close the executor (if it started) and let the starting thread end."""
        self._ready.wait()
        try:
            if self.executor is not None:
                self.executor.close()
        finally:
            self._closed.set()
            self._thread.join(timeout=30)

    def result(self) -> RayExecutor | None:
        """The started executor; a usage error if it could not start."""
        self._ready.wait()
        if isinstance(self.error, (PbsInputError, PbsMissingExtraError)):
            raise pytest.UsageError(f"{ERROR_PREFIX} {self.error}")
        if self.error is not None:
            raise self.error
        return self.executor


def start_executor(config: pytest.Config, settings: ExecutorSettings) -> ExecutorStart | None:
    """Start a non-default executor in the background (never for ``--collect-only``)."""
    if settings.name == "process" or config.option.collectonly:
        return None
    return ExecutorStart(config, settings)
