"""Benchmark of what each process pays before its first rollout, side by side.

Each measurement is a fresh interpreter (so nothing is imported yet), interleaved run by run:

- ``load``: ``load_policy`` of a LeRobot checkpoint (default: the bundled one) with the
  modules of :data:`pytest_pbs.policies.lean_imports.OFF_PATH` kept off the import path
  (``lean``) and with every import the normal one (``normal``: ``OFF_PATH`` emptied first),
  plus which of the heavy modules each left imported;
- ``plugin``: ``import pytest_pbs.plugin`` (every pytest process pays it: the controller and
  each xdist worker) in the working tree and, with ``--against REF``, in git revision REF's.

Printed: CPU time (``time.process_time`` of the child, all its threads) beside wall time,
medians over the repeats and the ratios. Usage::

    python benchmarks/start_up.py --repeats 3
    python benchmarks/start_up.py --repeats 3 --against main
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = REPO / "examples" / "checkpoints" / "act_tabletop"
HEAVY = (
    "datasets",
    "pandas",
    "pyarrow",
    "av",
    "deepdiff",
    "lerobot.envs",
    "torch._dynamo",
    "sympy",
)

_LOAD = """
import json, sys, time
t0, w0 = time.process_time(), time.perf_counter()
import pytest_pbs.policies.lean_imports as lean
if sys.argv[1] == "normal":
    lean.OFF_PATH.clear()
from pytest_pbs.policies.lerobot_policy import load_policy
load_policy(sys.argv[2], num_threads=1)
print(json.dumps({"cpu_s": time.process_time() - t0, "wall_s": time.perf_counter() - w0,
                  "heavy": [m for m in sys.argv[3].split(",") if m in sys.modules]}))
"""

_PLUGIN = """
import json, sys, time
t0, w0 = time.process_time(), time.perf_counter()
import pytest_pbs.plugin
print(json.dumps({"cpu_s": time.process_time() - t0, "wall_s": time.perf_counter() - w0,
                  "scipy": "scipy" in sys.modules}))
"""


def _child(code: str, args: list[str], tree: Path) -> dict[str, Any]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tree), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("HF_HUB_OFFLINE", "1")
    out = subprocess.run(
        [sys.executable, "-c", code, *args],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return result


def _export(ref: str, into: Path) -> Path:
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", "--format=tar", ref, "pytest_pbs"],
        capture_output=True,
        check=True,
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def _summary(label: str, runs: list[dict[str, Any]]) -> tuple[float, float]:
    cpu = statistics.median(r["cpu_s"] for r in runs)
    wall = statistics.median(r["wall_s"] for r in runs)
    each = " / ".join(f"{r['cpu_s']:.2f}" for r in runs)
    print(f"  {label:<28} {wall:6.2f} s wall  {cpu:6.2f} s CPU   (CPU of each run: {each})")
    return wall, cpu


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", type=Path, default=CHECKPOINT)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--against", default=None, help="also time the plugin import at REF")
    parser.add_argument("--modes", default="load,plugin", help="comma list of load, plugin")
    args = parser.parse_args(argv)
    modes = set(args.modes.split(","))
    runs: dict[str, list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory(prefix="pbs-start-up-") as scratch:
        trees = [("working tree", REPO)]
        if args.against:
            trees.insert(0, (args.against, _export(args.against, Path(scratch))))
        for repeat in range(1, args.repeats + 1):
            if "load" in modes:
                for kind in ("normal", "lean"):
                    res = _child(_LOAD, [kind, str(args.policy), ",".join(HEAVY)], REPO)
                    runs.setdefault(f"load_policy, {kind}", []).append(res)
                    print(
                        f"[{repeat}] load_policy {kind:<6}: {res['wall_s']:5.2f} s wall "
                        f"{res['cpu_s']:5.2f} s CPU  heavy modules imported: {res['heavy']}  "
                        f"(load {os.getloadavg()[0]:.1f})",
                        flush=True,
                    )
            if "plugin" in modes:
                for label, tree in trees:
                    res = _child(_PLUGIN, [], tree)
                    runs.setdefault(f"plugin import, {label}", []).append(res)
                    print(
                        f"[{repeat}] import pytest_pbs.plugin ({label}): {res['wall_s']:5.2f} s "
                        f"wall {res['cpu_s']:5.2f} s CPU  scipy imported: {res['scipy']}  "
                        f"(load {os.getloadavg()[0]:.1f})",
                        flush=True,
                    )
    print(f"\nmedians over {args.repeats} interleaved repeat(s):")
    medians = {key: _summary(key, value) for key, value in runs.items()}
    pairs = [("load_policy, normal", "load_policy, lean")]
    if args.against:
        pairs.append((f"plugin import, {args.against}", "plugin import, working tree"))
    for before, after in pairs:
        if before in medians and after in medians:
            (wb, cb), (wa, ca) = medians[before], medians[after]
            print(
                f"{before} -> {after}: {wb / wa:.2f}x wall, {cb / ca:.2f}x CPU "
                f"({cb - ca:.2f} s CPU less)"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
