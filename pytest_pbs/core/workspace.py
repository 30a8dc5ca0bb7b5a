"""The distractor workspace Omega and its N x N grid of cells (docs/method.md §2)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from pytest_pbs.errors import PbsInputError


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned workspace ``[xmin, xmax] x [ymin, ymax]`` in the scene's world frame (metres).

    Attributes
    ----------
    xmin, xmax, ymin, ymax : float
        Bounds; ``xmin < xmax`` and ``ymin < ymax``, all finite.
    """

    xmin: float
    xmax: float
    ymin: float
    ymax: float

    def __post_init__(self) -> None:
        values = (self.xmin, self.xmax, self.ymin, self.ymax)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise PbsInputError(f"workspace bounds must be finite numbers, got {values}")
        if not (self.xmin < self.xmax and self.ymin < self.ymax):
            raise PbsInputError(
                f"workspace {values} is empty or inverted: need xmin < xmax and ymin < ymax"
            )
        widths = (self.xmax - self.xmin, self.ymax - self.ymin)
        if not all(math.isfinite(w) for w in widths):
            raise PbsInputError(
                f"workspace {values} is too large: its width or depth overflows to infinity"
            )

    @classmethod
    def from_sequence(cls, values: object, where: str = "workspace") -> Workspace:
        """Build a workspace from ``(xmin, xmax, ymin, ymax)`` or ``"xmin,xmax,ymin,ymax"``.

        Parameters
        ----------
        values
            Four numbers, as a sequence or a comma-separated string.
        where
            Where the value came from, named in the error message.
        """
        if isinstance(values, Workspace):
            return values
        if isinstance(values, str):
            parts: list[object] = [p.strip() for p in values.split(",")]
        elif isinstance(values, (list, tuple)):
            parts = list(values)
        else:
            raise PbsInputError(
                f"invalid workspace {values!r} from {where}: expected XMIN,XMAX,YMIN,YMAX"
            )
        if len(parts) != 4:
            raise PbsInputError(
                f"invalid workspace {values!r} from {where}: expected 4 numbers "
                f"XMIN,XMAX,YMIN,YMAX, got {len(parts)}"
            )
        try:
            nums = [float(p) for p in parts]  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise PbsInputError(
                f"invalid workspace {values!r} from {where}: not all bounds are numbers"
            ) from None
        try:
            return cls(*nums)
        except PbsInputError as exc:
            raise PbsInputError(f"invalid workspace from {where}: {exc}") from None

    def as_tuple(self) -> tuple[float, float, float, float]:
        """Return ``(xmin, xmax, ymin, ymax)``."""
        return (self.xmin, self.xmax, self.ymin, self.ymax)

    def contains(self, x: float, y: float) -> bool:
        """Whether ``(x, y)`` lies inside the closed workspace rectangle."""
        return self.xmin <= x <= self.xmax and self.ymin <= y <= self.ymax


@dataclass(frozen=True)
class Grid:
    """``N x N`` grid of equal cells over a workspace.

    Cell convention (docs/method.md §2): ``col = floor((x - xmin) / dx)``,
    ``row = floor((y - ymin) / dy)``, clipped to ``[0, N - 1]``; row 0 is the smallest y.

    Attributes
    ----------
    workspace : Workspace
        The rectangle being divided.
    n : int
        Cells per side, ``n >= 1``.
    """

    workspace: Workspace
    n: int

    def __post_init__(self) -> None:
        if isinstance(self.n, bool) or not isinstance(self.n, int) or self.n < 1:
            raise PbsInputError(f"grid size must be an integer >= 1, got {self.n!r}")

    @property
    def dx(self) -> float:
        """Cell width along x (metres)."""
        return (self.workspace.xmax - self.workspace.xmin) / self.n

    @property
    def dy(self) -> float:
        """Cell height along y (metres)."""
        return (self.workspace.ymax - self.workspace.ymin) / self.n

    @property
    def n_cells(self) -> int:
        """Number of cells, ``n * n``."""
        return self.n * self.n

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """Return ``(row, col)`` of the cell holding ``(x, y)`` (clipped to the grid)."""
        col = math.floor((x - self.workspace.xmin) / self.dx)
        row = math.floor((y - self.workspace.ymin) / self.dy)
        return (min(max(row, 0), self.n - 1), min(max(col, 0), self.n - 1))

    def cell_bounds(self, row: int, col: int) -> tuple[float, float, float, float]:
        """World bounds ``(xmin, xmax, ymin, ymax)`` of cell ``(row, col)``."""
        ws = self.workspace
        return (
            ws.xmin + col * self.dx,
            ws.xmin + (col + 1) * self.dx,
            ws.ymin + row * self.dy,
            ws.ymin + (row + 1) * self.dy,
        )

    def cell_center(self, row: int, col: int) -> tuple[float, float]:
        """World coordinates of the centre of cell ``(row, col)``."""
        x0, x1, y0, y1 = self.cell_bounds(row, col)
        return ((x0 + x1) / 2, (y0 + y1) / 2)

    def cells(self) -> list[tuple[int, int]]:
        """All ``(row, col)`` pairs in row-major order."""
        return [(r, c) for r in range(self.n) for c in range(self.n)]
