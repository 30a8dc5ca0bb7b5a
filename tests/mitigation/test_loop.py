"""The whole mitigation loop (``pytest-pbs mitigate``, as ``make mitigate`` runs it) on a 3 x 3
grid: real runs, few steps.

Uncover with the bundled policy, build the manifest, collect expert demos at its positions,
LoRA fine-tune for a handful of steps, re-evaluate on fresh seeds, and write
``mitigation.json`` + ``mitigation.html``. The numbers are not checked for improvement (ten
optimisation steps cannot fix anything); the files and their contract are.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
SIDE_KEYS = {"fr", "region_llr", "morans_i", "fr_in_region", "fr_out_region", "n_rollouts"}


def test_mitigation_loop_on_a_3x3_grid(tmp_path: Path) -> None:
    pytest.importorskip("lerobot")
    pytest.importorskip("peft")
    out = tmp_path / "report"
    original = out / "mitigation" / "original"
    collect = [
        sys.executable,
        str(ROOT / "examples" / "collect_demos.py"),
        f"--root={original}",
        "--episodes=4",
        "--seed=1000",
    ]
    done = subprocess.run(collect, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    command = [
        sys.executable,
        "-m",
        "pytest_pbs.cli",
        "mitigate",
        str(ROOT / "examples" / "test_bundled_policy.py"),
        f"--policy={ROOT / 'examples' / 'checkpoints' / 'act_tabletop'}",
        f"--out={out}",
        f"--original={original}",
        "--scene=tabletop",
        "--scene-arg=image_size=64",
        "--grid=3",
        "--k=8",
        "--demos=6",
        "--steps=10",
        "--batch-size=8",
        "--workers=2",
    ]
    # from a folder outside the repository, as an installed wheel runs it
    done = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]

    summary = json.loads((out / "mitigation.json").read_text())
    assert summary["region"], "the 3 x 3 uncover run found no blind spot to mitigate"
    for side in ("before", "after"):
        assert set(summary[side]) >= SIDE_KEYS, side
        assert summary[side]["n_rollouts"] > 0
    assert summary["seeds"]["after"] != summary["seeds"]["before"]
    assert summary["n_demos"] > 0
    adapter = Path(summary["adapter"])
    adapter = adapter if adapter.is_absolute() else ROOT / adapter
    assert (adapter / "adapter_config.json").is_file()
    assert (adapter / "adapter_model.safetensors").is_file()
    html = (out / "mitigation.html").read_text()
    assert "before" in html.lower() and "after" in html.lower()
    assert set(summary["stage_seconds"]) >= {
        "uncover round 1",
        "collect demos round 1",
        "finetune round 1",
        "re-evaluate round 1",
    }
