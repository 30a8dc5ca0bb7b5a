"""A LIBERO map is reproducible: the same rollouts, outcomes and step counts however it is run.

The example (the bundled policy, LIBERO's own success check) runs on a 2 x 2 grid, K = 2, four
ways at once: twice in one process each, over two xdist workers, and with two rollouts stepped
in lockstep (``--pbs-batch=2``). Every rollout's position, seed, outcome and step count must be
the same in all four rollout logs. And across hosts: rollouts of the committed K = 20 map, made
on another machine, must come out the same here (torch's kernels pinned to AVX2 on import of
``pytest_pbs.sim.libero``; verified between AMD hosts, an expected failure on others).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from functools import partial
from pathlib import Path

import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

from pytest_pbs.errors import PbsMissingExtraError  # noqa: E402
from pytest_pbs.sim.libero import ensure_libero_config, pin_torch_cpu_kernels  # noqa: E402

try:
    ensure_libero_config()
except PbsMissingExtraError as exc:
    pytest.skip(
        f"LIBERO lives in its own venv: run `make setup-libero` and "
        f"`.venv-libero/bin/python -m pytest tests/libero` ({exc})",
        allow_module_level=True,
    )

REPO = Path(__file__).resolve().parents[2]
#: The committed K = 20 map of the policy with a blind spot, and that policy.
COMMITTED_LOG = (
    REPO
    / "docs/libero-demo/blind-spot"
    / "test_libero_pbs__test_libero_policy_has_no_blind_spot.rollouts.jsonl"
)
COMMITTED_POLICY = REPO / "examples/libero/checkpoints/act_libero_spatial0_far"
#: The run modes compared: plain twice, two xdist workers, two rollouts in lockstep.
MODES = {
    "plain": ["-p", "no:xdist"],
    "plain-again": ["-p", "no:xdist"],
    "two-workers": ["-n", "2"],
    "batched": ["-p", "no:xdist", "--pbs-batch=2"],
}


def _start(mode: str, report: Path) -> subprocess.Popen[bytes]:
    """Start one mode's run; its output goes to ``report``/output.txt."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    report.mkdir(parents=True)
    with (report / "output.txt").open("wb") as output:
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pytest",
                "examples/libero",
                *MODES[mode],
                "-p",
                "no:cacheprovider",
                "-p",
                "no:randomly",
                "--pbs-grid=2",
                "--pbs-k=2",
                "--pbs-permutations=0",
                f"--pbs-report={report}",
                "-q",
            ],
            env=env,
            cwd=REPO,
            stdout=output,
            stderr=subprocess.STDOUT,
        )


def _rollouts(mode: str, run: subprocess.Popen[bytes], report: Path) -> list[tuple[object, ...]]:
    """Wait for one mode's run and read its rollout log, sorted by cell and index."""
    code = run.wait(timeout=1800)
    output = (report / "output.txt").read_text(errors="replace")
    assert code in (0, 1), f"{mode} exited {code}: {output[-6000:]}"
    (log,) = report.glob("*.rollouts.jsonl")
    rows = [json.loads(line) for line in log.read_text().splitlines()[1:]]
    keys = ("k", "seed", "x", "y", "failed", "steps")
    return sorted((tuple(r["cell"]), *(r[key] for key in keys), r.get("error")) for r in rows)


def test_the_same_rollouts_in_every_mode(tmp_path: Path) -> None:
    # The four runs go at once: the same rollouts must come out under each other's load too,
    # and the test takes the time of its slowest run, not of all four in turn.
    started = {mode: _start(mode, tmp_path / mode) for mode in MODES}
    try:
        runs = {mode: _rollouts(mode, run, tmp_path / mode) for mode, run in started.items()}
    finally:
        for run in started.values():
            run.kill()  # a no-op for the runs that ended; stops the rest after a failure
    reference = runs["plain"]
    assert len(reference) == 8 and all(row[-1] is None for row in reference)
    for mode, rows in runs.items():
        assert rows == reference, f"{mode} differs from a plain run"


def _cpu_vendor() -> str:
    """The CPU's vendor id (``AuthenticAMD``, ``GenuineIntel``), or ``unknown``."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown"
    for line in text.splitlines():
        if line.startswith("vendor_id"):
            return line.split(":", 1)[1].strip()
    return "unknown"


@pytest.mark.xfail(
    _cpu_vendor() != "AuthenticAMD",
    reason="replaying the committed LIBERO maps is verified on an AMD EPYC only: MKL's matrix "
    "kernels are chosen per CPU, and on an Intel Xeon the rollouts differed (docs/libero.md, "
    "'Where it stops')",
    strict=False,
)
def test_the_committed_map_reproduces_on_this_host(monkeypatch: pytest.MonkeyPatch) -> None:
    # The map was made on another machine; the first rollout of every sixth feasible cell (in
    # cell order, 5 of 520) must take the same outcome and step count here.
    import torch

    if pin_torch_cpu_kernels() is None:  # not x86-64: nothing is pinned
        pytest.skip(f"the committed map was made on x86-64; this is {platform.machine()}")
    assert torch.backends.cpu.get_cpu_capability() == "AVX2", (
        f"torch runs {torch.backends.cpu.get_cpu_capability()} kernels here, not AVX2: "
        "ATEN_CPU_CAPABILITY is set to something else, or torch ran before pytest_pbs.sim.libero "
        "was imported"
    )
    monkeypatch.syspath_prepend(str(REPO / "examples" / "libero"))
    from libero_example import open_exact, settings  # type: ignore[import-not-found]

    from pytest_pbs.run.rollout import run_rollout
    from pytest_pbs.sim import load_scene

    rows = [json.loads(line) for line in COMMITTED_LOG.read_text().splitlines()[1:]]
    chosen = sorted((r for r in rows if r["k"] == 0), key=lambda r: tuple(r["cell"]))[::6]
    scene_factory = partial(load_scene, "libero", **settings())
    policy = open_exact(str(COMMITTED_POLICY), scene=scene_factory, num_threads=1)
    scene = scene_factory()
    try:
        here = []
        for row in chosen:
            result = run_rollout(scene, policy, (row["x"], row["y"]), row["seed"])
            here.append((tuple(row["cell"]), result.failed, result.steps, result.error))
    finally:
        scene.close()
    committed = [(tuple(r["cell"]), r["failed"], r["steps"], None) for r in chosen]
    assert len(chosen) == 5
    assert here == committed, "the committed map's rollouts differ on this host"


@pytest.mark.parametrize("preset", [None, "default"])
def test_importing_the_libero_backend_pins_torch_kernels(preset: str | None) -> None:
    # AVX2 unless the user chose other kernels; torch reads the variable at its first operation.
    if pin_torch_cpu_kernels() is None:
        pytest.skip(f"the pin is for x86-64 hosts; this is {platform.machine()}")
    env = {k: v for k, v in os.environ.items() if k != "ATEN_CPU_CAPABILITY"}
    if preset is not None:
        env["ATEN_CPU_CAPABILITY"] = preset
    code = "import pytest_pbs.sim.libero, torch; print(torch.backends.cpu.get_cpu_capability())"
    shown = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.split()[-1]
    assert shown == ("AVX2" if preset is None else "DEFAULT")
