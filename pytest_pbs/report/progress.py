"""The progress line shown while rollouts run: cells done / total, rollouts/s, failures so far."""

from __future__ import annotations

import time
from dataclasses import dataclass, field


@dataclass
class Progress:
    """Counts cell reports as they arrive (on the controller, whatever the worker count).

    Attributes
    ----------
    total_cells : int
        Cell items collected (0 until known).
    interval : float
        Least number of seconds between two progress lines.
    """

    total_cells: int = 0
    interval: float = 5.0
    cells_done: int = 0
    rollouts: int = 0
    failures: int = 0
    errors: int = 0
    started: float = field(default_factory=time.monotonic)
    _last_line: float = field(default_factory=time.monotonic, repr=False)

    def add(self, records: list[dict[str, object]]) -> None:
        """Count one finished cell and its records."""
        self.cells_done += 1
        for record in records:
            if record.get("error") is not None:
                self.errors += 1
            else:
                self.rollouts += 1
                self.failures += bool(record.get("failed"))

    def due(self, now: float | None = None) -> bool:
        """Whether a line should be shown now (throttled; always on the last cell)."""
        now = time.monotonic() if now is None else now
        if self.total_cells and self.cells_done >= self.total_cells:
            return True
        if now - self._last_line >= self.interval:
            self._last_line = now
            return True
        return False

    def line(self, now: float | None = None) -> str:
        """``pbs: 12/49 cells, 240 rollouts (9.8/s), 31 failures, 0 errors``."""
        now = time.monotonic() if now is None else now
        elapsed = max(now - self.started, 1e-9)
        total = str(self.total_cells) if self.total_cells else "?"
        return (
            f"pbs: {self.cells_done}/{total} cells, {self.rollouts} rollouts "
            f"({self.rollouts / elapsed:.1f}/s), {self.failures} failures, {self.errors} errors"
        )
