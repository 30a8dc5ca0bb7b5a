"""Placement geometry of a LIBERO scene: bodies, collision boxes, footprints and contacts.

Pure functions of a MuJoCo model and data (no LIBERO import), used by
:class:`~pytest_pbs.sim.libero.scene.LiberoScene` to tell feasible placements of the distractor
and to reject those that landed on something.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

__all__ = ["Box", "body_ids", "collision_aabb", "footprint_clear", "touching"]

#: World axis-aligned box ``(xmin, xmax, ymin, ymax, zmin, zmax)`` (metres).
Box = tuple[float, float, float, float, float, float]


def body_ids(model: Any, name: str) -> list[int]:
    """The object's root body ``<name>_main`` and all bodies below it."""
    root = int(model.body(f"{name}_main").id)
    ids = []
    for body in range(model.nbody):
        walk = body
        while walk not in (0, root):
            walk = int(model.body_parentid[walk])
        if walk == root:
            ids.append(body)
    return ids


def collision_aabb(model: Any, data: Any, name: str) -> Box:
    """World AABB of the object's collision geoms (a 2 cm box at its root if it has none)."""
    bodies = set(body_ids(model, name))
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for geom in range(model.ngeom):
        if int(model.geom_bodyid[geom]) not in bodies:
            continue
        if model.geom_contype[geom] == 0 and model.geom_conaffinity[geom] == 0:
            continue
        centre_local = model.geom_aabb[geom][:3]
        half_local = model.geom_aabb[geom][3:]
        rot = data.geom_xmat[geom].reshape(3, 3)
        centre = data.geom_xpos[geom] + rot @ centre_local
        half = np.abs(rot) @ half_local
        lo = np.minimum(lo, centre - half)
        hi = np.maximum(hi, centre + half)
    if not np.all(np.isfinite(lo)):
        pos = data.xpos[model.body(f"{name}_main").id]
        lo, hi = pos - 0.01, pos + 0.01
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), float(lo[2]), float(hi[2]))


def footprint_clear(
    mine: tuple[float, float, float, float],
    others: Iterable[tuple[float, float, float, float]],
    margin: float,
) -> bool:
    """Whether the xy box ``mine`` stays ``margin`` clear of every box of ``others``."""
    for other in others:
        if (
            mine[0] < other[1] + margin
            and other[0] < mine[1] + margin
            and mine[2] < other[3] + margin
            and other[2] < mine[3] + margin
        ):
            return False
    return True


def touching(model: Any, data: Any, mine: set[int], owner: dict[int, str]) -> set[str]:
    """Names (values of ``owner``, body id -> name) of what bodies ``mine`` are in contact with."""
    found: set[str] = set()
    for contact in data.contact[: data.ncon]:
        b1 = int(model.geom_bodyid[contact.geom1])
        b2 = int(model.geom_bodyid[contact.geom2])
        if b1 in mine and b2 in owner:
            found.add(owner[b2])
        elif b2 in mine and b1 in owner:
            found.add(owner[b1])
    return found
