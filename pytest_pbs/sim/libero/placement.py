"""Placement geometry of a LIBERO scene: bodies, collision boxes, footprints and contacts.

Pure functions of a MuJoCo model and data (no LIBERO import), used by
:class:`~pytest_pbs.sim.libero.scene.LiberoScene` to tell feasible placements of the distractor
and to reject those that landed on something.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

__all__ = ["Box", "body_ids", "collision_aabb", "footprint_clear", "settle_problem", "touching"]

#: Placement checks after settling (metres).
LANDED_ON_TOLERANCE = 0.01
DRIFT_TOLERANCE = 0.02
PUSH_TOLERANCE = 0.01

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


def settle_problem(
    where: str,
    position: np.ndarray,
    xy: tuple[float, float],
    rest_z: float,
    moved: Mapping[str, float],
    touched: Callable[[], set[str]],
) -> str | None:
    """What is wrong with a distractor that settled at ``position``, or ``None``.

    Parameters
    ----------
    where
        How the placement is named in the message.
    position
        Its root's position after settling (metres).
    xy
        Where it was put.
    rest_z
        Its root's height when it rests on the table.
    moved
        How far every other object moved while it settled (metres, by name).
    touched
        The names of what it is in contact with (asked last: it reads the contacts).
    """
    rise = float(position[2] - rest_z)
    if rise > LANDED_ON_TOLERANCE:
        return f"{where} landed on something: it rests {rise * 1000:.0f} mm above the table"
    drift = float(np.hypot(position[0] - xy[0], position[1] - xy[1]))
    if drift > DRIFT_TOLERANCE or rise < -LANDED_ON_TOLERANCE:
        return (
            f"{where} did not stay put: moved {drift * 1000:.0f} mm sideways and "
            f"{rise * 1000:.0f} mm in height while settling"
        )
    for name, distance in moved.items():
        if distance > PUSH_TOLERANCE:
            return f"{where} pushed {name} by {distance * 1000:.0f} mm while settling"
    contacts = touched()
    if contacts:
        return f"{where} landed on something: it touches {', '.join(sorted(contacts))}"
    return None
