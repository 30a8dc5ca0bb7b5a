"""The manifest names no machine path, and the placement guide's subtitle fits on the page."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from pytest_pbs.report.manifest import (
    build_manifest,
    portable_policy,
    write_manifest,
    write_placement_guide,
)


def _manifest(report: dict, policy: str | None, instruction: str = "put the red cube in the bowl"):
    return build_manifest(
        report, scene_name="tabletop", instruction=instruction, policy=policy, feasible=None
    )


def test_absolute_checkpoint_is_stored_relative_to_the_manifest(
    synthetic: tuple, tmp_path: Path
) -> None:
    _, _, report = synthetic
    checkpoint = tmp_path / "repo" / "checkpoints" / "act"
    checkpoint.mkdir(parents=True)
    out = tmp_path / "repo" / "pbs-report" / "x.manifest.json"
    write_manifest(_manifest(report, str(checkpoint)), out)
    stored = json.loads(out.read_text())["policy"]
    assert stored == os.path.join("..", "checkpoints", "act")
    assert (out.parent / stored).resolve() == checkpoint.resolve()


@pytest.mark.parametrize(
    "policy", ["checkpoints/act", "lerobot/act_aloha", "ws://127.0.0.1:8000", None]
)
def test_other_policies_are_stored_as_given(
    synthetic: tuple, tmp_path: Path, policy: str | None
) -> None:
    _, _, report = synthetic
    out = write_manifest(_manifest(report, policy), tmp_path / "x.manifest.json")
    assert json.loads(out.read_text())["policy"] == policy
    assert portable_policy(policy, tmp_path) == policy


def test_missing_absolute_path_is_kept(tmp_path: Path) -> None:
    gone = str(tmp_path / "deleted-checkpoint")
    assert portable_policy(gone, tmp_path / "report") == gone


def test_guide_subtitle_is_not_clipped(synthetic: tuple, tmp_path: Path) -> None:
    """The title band's outermost pixel columns stay background: no text runs off the page."""
    matplotlib_image = pytest.importorskip("matplotlib.image")
    _, _, report = synthetic
    long_policy = str(tmp_path / "a" / "rather" / "long" / "checkpoint" / "folder" / "act")
    manifest = _manifest(
        report, long_policy, instruction="pick up the black bowl between the plate and the ramekin"
    )
    png = write_placement_guide(manifest, None, tmp_path / "x.placement.png")
    image = matplotlib_image.imread(str(png))[..., :3]
    band = image[: int(image.shape[0] * 0.12)]
    edges = np.concatenate([band[:, :8], band[:, -8:]], axis=1)
    assert edges.min() > 0.9, "text reaches the left or right edge of the guide"
