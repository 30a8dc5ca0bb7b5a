"""Where the object to pick may stand: a seeded jitter rectangle, clear of everything else.

With ``pick_jitter = (jx, jy)`` every episode moves the task's object to pick by an offset
drawn uniformly from ``[-jx, jx] x [-jy, jy]`` (from the episode's seed), as LIBERO-PRO and
LIBERO-Plus perturb LIBERO's object layouts, so that a policy has to find the object in its
image. An offset is drawn again, from the same stream, while the object would touch another
object or fixture (MuJoCo's own contacts) or come closer than the margin to the distractor's
footprint: the distractor may then stand where the object usually is, and the object stands
beside it. A distractor position is feasible only if at least :data:`MIN_FREE_SHARE` of a grid
of offsets over the rectangle leaves room for the object.

:class:`PickJitter` does it in a scene's simulation; the rest are pure functions of xy boxes
``(xmin, xmax, ymin, ymax)`` (metres), offsets and a generator.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

from pytest_pbs.sim.libero.placement import body_ids, footprint_clear, touching

__all__ = [
    "MIN_FREE_SHARE",
    "Offset",
    "PickJitter",
    "XYBox",
    "draw_offset",
    "free_share",
    "offset_grid",
]

#: xy box ``(xmin, xmax, ymin, ymax)`` (metres).
XYBox = tuple[float, float, float, float]
#: An xy offset (metres).
Offset = tuple[float, float]
#: Share of the grid of offsets that must leave room for the object to pick.
MIN_FREE_SHARE = 0.25
#: Offsets per side of the grid that measures the free share.
SHARE_GRID = 9
#: Draws before an episode gives up (the placement is then rejected).
MAX_DRAWS = 200
#: Clearance kept between the object to pick and the distractor's footprint (metres).
MARGIN = 0.01


def shifted(box: XYBox, offset: Offset) -> XYBox:
    """``box`` moved by ``offset``."""
    dx, dy = offset
    return (box[0] + dx, box[1] + dx, box[2] + dy, box[3] + dy)


def offset_grid(jitter: Offset) -> list[Offset]:
    """:data:`SHARE_GRID` x :data:`SHARE_GRID` offsets spanning the jitter rectangle."""
    xs = np.linspace(-jitter[0], jitter[0], SHARE_GRID)
    ys = np.linspace(-jitter[1], jitter[1], SHARE_GRID)
    return [(float(dx), float(dy)) for dx in xs for dy in ys]


def free_share(pick: XYBox, free: Iterable[Offset], distractor: XYBox, margin: float) -> float:
    """Share of the grid (:func:`offset_grid`) left for the object to pick beside the
    distractor: of the offsets ``free`` of every other object, those where ``pick`` moved by
    the offset stays ``margin`` clear of the ``distractor`` footprint."""
    room = sum(footprint_clear(shifted(pick, o), [distractor], margin) for o in free)
    return room / SHARE_GRID**2


def draw_offset(
    rng: np.random.Generator, jitter: Offset, fits: Callable[[Offset], bool]
) -> Offset | None:
    """The first of ``rng``'s uniform draws over the jitter rectangle for which ``fits``
    holds; ``None`` after :data:`MAX_DRAWS` draws."""
    for _ in range(MAX_DRAWS):
        dx = float(rng.uniform(-jitter[0], jitter[0]))
        dy = float(rng.uniform(-jitter[1], jitter[1]))
        if fits((dx, dy)):
            return (dx, dy)
    return None


class PickJitter:
    """The jitter of one scene's object to pick, in that scene's simulation.

    Parameters
    ----------
    sim
        robosuite's ``MjSim`` of the scene.
    pick
        Name of the object to pick.
    others
        Footprints of every other object and fixture but the distractor, by name (their
        bodies are the ones the object must not touch).
    jitter
        Half sides of the jitter rectangle (metres).
    """

    def __init__(self, sim: Any, pick: str, others: Mapping[str, XYBox], jitter: Offset) -> None:
        self.sim = sim
        self.pick = pick
        self.jitter = jitter
        model = sim.model._model
        self._adr = int(model.jnt_qposadr[model.joint(f"{pick}_joint0").id])
        self._mine = set(body_ids(model, pick))
        self._owner = {
            body: name for name in others if name != pick for body in body_ids(model, name)
        }
        self._box = others[pick]
        self._free: list[Offset] = []

    def measure_room(self, start_qpos: np.ndarray) -> None:
        """Find the offsets of :func:`offset_grid` where the object touches nothing else,
        from the episode-start state ``start_qpos`` (the live state is restored)."""
        self._free = [o for o in offset_grid(self.jitter) if self._fits_others(start_qpos, o)]

    def room_beside(self, distractor: XYBox) -> float:
        """Share of the grid left for the object beside a distractor with this footprint."""
        return free_share(self._box, self._free, distractor, MARGIN)

    def draw(self, start_qpos: np.ndarray, distractor: XYBox | None, seed: int) -> Offset | None:
        """Move the object by the first seeded draw that fits beside ``distractor`` (a
        footprint, or ``None`` when removed); the offset, or ``None`` if nothing fitted."""
        box = self._box

        def fits(offset: Offset) -> bool:
            if distractor is not None and not footprint_clear(
                shifted(box, offset), [distractor], MARGIN
            ):
                return False
            return self._fits_others(start_qpos, offset)

        offset = draw_offset(np.random.default_rng(int(seed)), self.jitter, fits)
        if offset is not None:
            self._move(start_qpos, offset)
        return offset

    def _move(self, start_qpos: np.ndarray, offset: Offset) -> None:
        adr = self._adr
        data = self.sim.data._data
        data.qpos[adr : adr + 2] = start_qpos[adr : adr + 2] + np.asarray(offset)
        self.sim.forward()

    def _fits_others(self, start_qpos: np.ndarray, offset: Offset) -> bool:
        self._move(start_qpos, offset)
        try:
            model, data = self.sim.model._model, self.sim.data._data
            return not touching(model, data, self._mine, self._owner)
        finally:
            self._move(start_qpos, (0.0, 0.0))
