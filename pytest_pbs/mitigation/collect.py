"""Collect demonstrations at the positions of a demo-collection manifest (docs/method.md §5).

In simulation the scene's scripted expert stands in for the teleoperator. Only successful
episodes are kept, as a LeRobotDataset; the manifest on disk is updated after every success,
so an interrupted collection resumes where it stopped (its ``missing`` counts).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pytest_pbs.errors import PbsInputError

if TYPE_CHECKING:
    from pytest_pbs.core.documents import ManifestPositionJson
    from pytest_pbs.core.interfaces import Scene


@dataclass(frozen=True)
class CollectSummary:
    """What :func:`collect_from_manifest` did.

    Attributes
    ----------
    dataset : str
        The LeRobotDataset folder.
    collected : int
        Positions that yielded a successful demonstration in this call.
    already : int
        Positions collected by an earlier call (skipped).
    unsuccessful : list of int
        Ids of positions where no attempt succeeded.
    missing : int
        Demonstrations still missing after this call.
    attempts : int
        Episodes run in this call.
    wall_time : float
        Seconds spent.
    """

    dataset: str
    collected: int
    already: int
    unsuccessful: list[int] = field(default_factory=list)
    missing: int = 0
    attempts: int = 0
    wall_time: float = 0.0


def attempt_seed(seed: int, attempt: int) -> int:
    """Seed of retry ``attempt`` (0 = the manifest's own seed) at a position."""
    if attempt == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), attempt]).generate_state(1)[0])


def collect_from_manifest(
    manifest_path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    attempts: int = 3,
    horizon: int | None = None,
    scene: Scene | None = None,
    log: Callable[[str], None] = print,
) -> CollectSummary:
    """Run the scene's scripted expert at every manifest position not yet collected.

    Parameters
    ----------
    manifest_path
        A ``<stem>.manifest.json``; updated in place (``collected`` flags, ``missing`` counts).
    out
        LeRobotDataset folder; created, or appended to when it exists.
    attempts
        Episodes tried per position (other seeds after a failure) before giving up on it.
    horizon
        Control steps per episode (default: the scene's).
    scene
        The scene to use; default ``load_scene(manifest["scene"])``.
    log
        Receives one progress line per position.
    """
    from pytest_pbs.report.manifest import mark_collected, read_manifest, write_manifest

    path = Path(manifest_path)
    manifest = read_manifest(path)
    scene = scene if scene is not None else _manifest_scene(manifest, path)
    if attempts < 1:
        raise PbsInputError(f"invalid attempts {attempts}: must be >= 1")
    out_dir = Path(out)
    positions = manifest.get("positions", [])
    pending = [p for p in positions if not p.get("collected")]
    already = len(positions) - len(pending)
    tried = 0
    unsuccessful: list[int] = []
    start = time.perf_counter()
    for number, position in enumerate(pending, start=1):
        success, episodes = _demonstrate(scene, position, out_dir, attempts, horizon)
        tried += episodes
        if success:
            manifest = mark_collected(manifest, [int(position["id"])])
            write_manifest(manifest, path)
        else:
            unsuccessful.append(int(position["id"]))
        outcome = "ok" if success else f"no success in {attempts} attempts"
        log(f"collect: position {number}/{len(pending)} {_where(position)}: {outcome}")
    return CollectSummary(
        dataset=str(out_dir),
        collected=len(pending) - len(unsuccessful),
        already=already,
        unsuccessful=unsuccessful,
        missing=int(manifest.get("missing", 0)),
        attempts=tried,
        wall_time=round(time.perf_counter() - start, 2),
    )


def _manifest_scene(manifest: Mapping[str, object], path: Path) -> Scene:
    """The scene the manifest names, loaded; a manifest of a real robot names none."""
    name = manifest.get("scene")
    if not name:
        raise PbsInputError(
            f"{path}: the manifest names no scene, so it cannot be collected in simulation; "
            "on a real robot, record with lerobot-record at its positions (see "
            "docs/mitigation.md)"
        )
    from pytest_pbs.sim import load_scene

    return load_scene(str(name))


def _demonstrate(
    scene: Scene, position: ManifestPositionJson, out: Path, attempts: int, horizon: int | None
) -> tuple[bool, int]:
    """Run the expert at one manifest position until an episode succeeds (it is kept in the
    dataset ``out``), at most ``attempts`` times; whether one did, and the episodes run."""
    from pytest_pbs.mitigation.datasets import record_episodes

    for attempt in range(attempts):
        seed = attempt_seed(int(position["seed"]), attempt)
        summary = record_episodes(
            scene,
            [(float(position["x"]), float(position["y"]), seed)],
            out,
            horizon=horizon,
            resume=True,
        )
        if summary.episodes_kept:
            return True, attempt + 1
    return False, attempts


def _where(position: ManifestPositionJson) -> str:
    return f"(id {position['id']}, x {position['x']:.3f} y {position['y']:.3f})"
