"""An OpenVLA-OFT rollout in the LIBERO venv: the client's wire format (json-numpy) is there,
and a real LIBERO observation goes out as OFT's LIBERO client sends it (runs from
.venv-libero; skips, saying why, from the main .venv)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

# Not ``pytest.importorskip("libero.libero")``: importing LIBERO before pytest_pbs.sim.libero
# has pointed LIBERO_CONFIG_PATH at this venv reads (or prompts for) ~/.libero/config.yaml.
from pytest_pbs.errors import PbsMissingExtraError  # noqa: E402
from pytest_pbs.run.rollout import run_rollout  # noqa: E402
from pytest_pbs.sim import load_scene  # noqa: E402
from pytest_pbs.sim.libero import ensure_libero_config  # noqa: E402

try:
    ensure_libero_config()
except PbsMissingExtraError as exc:
    pytest.skip(
        f"LIBERO lives in its own venv (it pins robosuite 1.4.0): run `make setup-libero` and "
        f"`.venv-libero/bin/python -m pytest tests/libero` ({exc})",
        allow_module_level=True,
    )

#: A free spot of libero_spatial task 0 (front right of the table, clear of every object).
FREE = (0.10, 0.35)
LIBERO_REQUIREMENTS = Path(__file__).resolve().parents[2] / "requirements" / "libero.txt"


def test_json_numpy_is_a_requirement_of_the_libero_venv() -> None:
    lines = [line.split("==")[0].strip() for line in LIBERO_REQUIREMENTS.read_text().splitlines()]
    assert "json-numpy" in lines
    assert importlib.util.find_spec("json_numpy") is not None, (
        "json-numpy is not installed in this venv: rebuild it with `make setup-libero`"
    )


def test_an_oft_rollout_in_libero_gets_past_the_import() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policies"))
    from loopback_servers import loopback_oft_server

    from pytest_pbs.policies import open_policy

    seen: list[dict[str, Any]] = []

    def model(obs: dict[str, Any], state: np.ndarray, task: str) -> np.ndarray:
        seen.append(obs)
        chunk = np.zeros((8, 7))
        chunk[:, -1] = 1.0  # OFT's "open", LIBERO's -1
        return chunk

    scene = load_scene(
        "libero",
        suite="libero_spatial",
        task_id=0,
        cameras=("agentview", "robot0_eye_in_hand"),
        image_size=128,
    )
    try:
        with loopback_oft_server(model) as server:
            client = open_policy(server.uri, scene=scene)
            result = run_rollout(scene, client, FREE, seed=0, horizon=9)
            client.close()
    finally:
        scene.close()
    assert result.error is None and result.steps == 9
    assert len(seen) == 2  # the whole chunk of 8 executed, then a new request
    first = seen[0]
    assert list(first) == ["full_image", "wrist_image", "state", "instruction"]
    assert first["full_image"].shape == (224, 224, 3) and first["state"].shape == (8,)
