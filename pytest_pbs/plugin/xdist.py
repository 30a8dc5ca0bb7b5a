"""What the plugin does with pytest-xdist's processes (registered only when xdist is loaded).

- :class:`XdistHooks`: the run's :class:`~pytest_pbs.plugin.config.PbsConfig` travels to every
  worker in ``workerinput`` (as pytest-randomly sends its seed).
- :func:`warm_up_session_end`: the idle controller imports what its session end needs while
  the workers roll out.
- :func:`release_xdist_workers`: the workers exit while the controller writes the reports,
  not after.
- :func:`exit_reason`: what became of a worker that crashed.
"""

from __future__ import annotations

import contextlib
import importlib
import signal
import threading
from typing import Any

import pytest

from pytest_pbs.plugin.config import WORKERINPUT_KEY
from pytest_pbs.plugin.state import state_of

__all__ = ["XdistHooks", "exit_reason", "release_xdist_workers", "warm_up_session_end"]


class XdistHooks:
    """Hooks that exist only with pytest-xdist."""

    @pytest.hookimpl
    def pytest_configure_node(self, node: Any) -> None:
        state = state_of(node.config)
        node.workerinput[WORKERINPUT_KEY] = state.config.to_workerinput()


def warm_up_session_end(with_reports: bool) -> threading.Thread:
    """Import what the session end imports on first use, in a background thread.

    The controller of a pytest-xdist run is idle while its workers run the rollouts, and what
    it does after the last one is the only part of the run no worker shares: the statistics'
    scipy modules and, with reports, matplotlib (its modules, font cache and first text
    drawing) would cost about 1 s there. Imports only, plus one drawing of a small off-screen
    figure that no one sees; whatever fails here (matplotlib missing, say) fails again where
    it is needed and is reported there. Join the thread before the session end uses them.

    Parameters
    ----------
    with_reports
        The run writes reports (``--pbs-report``): warm matplotlib as well.
    """

    def warm() -> None:
        # the regions' labelling; the scan's log-likelihoods, the power and the intervals
        for name in ("scipy.ndimage", "scipy.special"):
            with contextlib.suppress(Exception):
                importlib.import_module(name)
        if not with_reports:
            return
        with contextlib.suppress(Exception):
            from pytest_pbs.report import heatmaps, html, terminal  # noqa: F401  (imports only)

            figure = heatmaps.new_figure(1.0, 1.0)
            figure.text(0.5, 0.5, "pbs", fontsize=8, fontweight="bold")
            figure.add_axes((0.1, 0.1, 0.8, 0.8)).imshow([[0.0, 1.0]], interpolation="bilinear")
            figure.canvas.draw()

    thread = threading.Thread(target=warm, name="pbs-warm-up-session-end", daemon=True)
    thread.start()
    return thread


def release_xdist_workers(config: pytest.Config) -> threading.Thread | None:
    """Let pytest-xdist's workers exit now, in a background thread the caller joins before
    xdist's own session end runs.

    When the controller's session end begins, every worker has sent its last report and only
    waits to be told to exit, which xdist does after the last ``pytest_sessionfinish`` hook, so
    each worker's own exit (the interpreter's teardown of torch and its scenes, about 0.5 s)
    used to follow the controller's analysis and reports. Called at the start of the session
    end, the two overlap. This is xdist's own teardown (``NodeManager.teardown_nodes``: exit,
    join, kill after its timeout) run earlier; xdist's call to it later finds no worker left.

    Parameters
    ----------
    config
        The controller's pytest config.

    Returns
    -------
    threading.Thread or None
        The thread tearing the workers down (None without xdist workers, or where this xdist
        has no such teardown).
    """
    dsession = config.pluginmanager.getplugin("dsession")
    teardown = getattr(getattr(dsession, "nodemanager", None), "teardown_nodes", None)
    if not callable(teardown):
        return None
    thread = threading.Thread(target=teardown, name="pbs-release-xdist-workers", daemon=True)
    thread.start()
    return thread


def exit_reason(node: object) -> str:
    """ "worker gw1 crashed (signal SIGSEGV)": the worker process's fate, as far as known."""
    name = getattr(getattr(node, "gateway", None), "id", "?")
    popen = getattr(getattr(getattr(node, "gateway", None), "_io", None), "popen", None)
    code: int | None = None
    if popen is not None:
        try:
            code = popen.wait(timeout=5)
        except Exception:
            code = None
    if code is None:
        return f"worker {name} crashed (exit status unknown)"
    if code < 0:
        try:
            return f"worker {name} crashed (signal {signal.Signals(-code).name})"
        except ValueError:
            return f"worker {name} crashed (signal {-code})"
    return f"worker {name} crashed (exit code {code})"
