"""The conventions every figure of a report shares: colours, resolution, how text is drawn."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final, TypedDict

__all__ = [
    "DPI",
    "EMPTY_COLOR",
    "FR_CMAP",
    "LITERAL",
    "LLR_CMAP",
    "OUTCOME_COLORS",
    "REGION_COLOR",
    "ink_on",
]

#: Colormap of failure rates, always on the fixed scale 0..1.
FR_CMAP = "YlOrRd"
#: Colormap of cell LLRs, from 0 to the largest LLR (at least the scan's critical value).
LLR_CMAP = "viridis"
#: Outline colour of selected regions (drawn with a dark halo so it shows on any background).
REGION_COLOR = "#00e5ff"
#: Marker face colours of rollout outcomes.
OUTCOME_COLORS = {"failure": "#d7191c", "success": "#1a9641", "error": "#222222"}
#: Colour of cells with no rollout (infeasible, missing, or only errors).
EMPTY_COLOR = "#d9d9d9"


class _LiteralText(TypedDict):
    """The two text properties of :data:`LITERAL` (so that ``**LITERAL`` is checked key by key)."""

    parse_math: bool
    usetex: bool


#: Dots per inch of every figure (the placement guide prints at 1.5 times this).
DPI = 100
#: Keyword arguments of a matplotlib text that draw it exactly as given: a label holding
#: ``$...$`` is not math text (an unbalanced one would stop the whole figure), and no LaTeX run
#: is asked for whatever the user's ``text.usetex``. Every text from a user goes through them.
LITERAL: Final[_LiteralText] = {"parse_math": False, "usetex": False}


def ink_on(rgba: Sequence[float]) -> str:
    """White on a dark colour, near-black on a light one (by its luma)."""
    r, g, b = rgba[:3]
    return "white" if 0.299 * r + 0.587 * g + 0.114 * b < 0.5 else "#111111"
