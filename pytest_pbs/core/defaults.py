"""Defaults shared by the plugin, the CLI and the reports (each defined here once)."""

from __future__ import annotations

#: Demonstrations a demo-collection manifest asks for (``--pbs-demos`` / ``--demos``).
DEFAULT_DEMOS = 40
#: Folder of the run store (``--pbs-store``), relative to the working directory.
DEFAULT_STORE = ".pbs"
#: Pixel side of the top view a worker renders for the reports.
TOP_VIEW_SIZE = 512
