"""Loopback overhead of the openpi websocket adapter, per inference, beside the policy's own time.

Run: ``.venv/bin/python benchmarks/remote_overhead.py [--calls 200] [--policy-ms 0 20]``

A server (``pytest_pbs.policies.serve``) and a client (``pytest_pbs.policies.remote``) in one
process, a LIBERO-shaped request (two 224 x 224 images, 8-d state, prompt; two 128 px scene
images resized on the client) and a stand-in policy that sleeps ``policy-ms``. Printed side by
side, medians over the calls: the policy's own time (as the server measured it), the full
``select_action`` time, and the difference; the difference split into observation mapping
(resize, mirror) and the wire (msgpack + websocket round trip). The target is a wire time
below 5 ms per inference beside the fastest policy (a timed assert in the tests until it moved
here: a loaded CI machine must not fail a test on speed); the last line says whether it was met.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from pytest_pbs.policies.remote import LiberoObservationMapping, RemotePolicy
from pytest_pbs.policies.serve import OpenpiPolicyServer

#: The wire time per inference the adapter aims below (milliseconds, LIBERO-sized request).
WIRE_TARGET_MS = 5.0


class _SleepPolicy:
    """Stand-in policy: sleeps ``seconds``, answers a 10 x 7 chunk."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        end = time.perf_counter() + self.seconds
        while time.perf_counter() < end:
            pass
        return {"actions": np.zeros((10, 7))}


def _observation(rng: np.random.Generator) -> dict[str, Any]:
    return {
        "observation.state": rng.random(8).astype(np.float32),
        "observation.images.agentview": rng.integers(0, 255, (128, 128, 3), np.uint8),
        "observation.images.robot0_eye_in_hand": rng.integers(0, 255, (128, 128, 3), np.uint8),
        "task": "pick up the black bowl and place it on the plate",
    }


def measure(policy_ms: float, calls: int) -> dict[str, float]:
    """Median milliseconds per inference: policy, total, overhead, mapping, wire."""
    rng = np.random.default_rng(0)
    mapping = LiberoObservationMapping()
    with OpenpiPolicyServer(_SleepPolicy(policy_ms / 1000.0)) as server:
        client = RemotePolicy(server.uri, replan_steps=1, mapping=mapping)
        with client:
            client.select_action(_observation(rng))  # connect and warm up
            policy, total, mapped, wire = [], [], [], []
            for _ in range(calls):
                obs = _observation(rng)
                server_before = client.stats.server
                rt_before = client.stats.round_trip
                t0 = time.perf_counter()
                client.select_action(obs)
                t1 = time.perf_counter()
                policy.append(client.stats.server - server_before)
                total.append(t1 - t0)
                wire.append(client.stats.round_trip - rt_before - policy[-1])
                t2 = time.perf_counter()
                mapping(obs)
                mapped.append(time.perf_counter() - t2)
    med = {
        k: statistics.median(v) * 1000
        for k, v in {"policy": policy, "total": total, "mapping": mapped, "wire": wire}.items()
    }
    med["overhead"] = med["total"] - med["policy"]
    return med


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--policy-ms", type=float, nargs="+", default=[0.0, 20.0])
    args = parser.parse_args()
    print(
        f"{'policy ms':>10} {'total ms':>9} {'overhead ms':>12} {'mapping ms':>11} {'wire ms':>8}"
    )
    wires = []
    for ms in args.policy_ms:
        m = measure(ms, args.calls)
        wires.append(m["wire"])
        print(
            f"{m['policy']:10.2f} {m['total']:9.2f} {m['overhead']:12.2f} "
            f"{m['mapping']:11.2f} {m['wire']:8.2f}"
        )
    # As the test measured it: beside the fastest policy (a busy-waiting one competes for the
    # machine's cores with the server's event loop, which shows in its wire time).
    wire = wires[args.policy_ms.index(min(args.policy_ms))]
    met = "met" if wire < WIRE_TARGET_MS else "NOT met"
    print(
        f"target wire < {WIRE_TARGET_MS:.0f} ms per inference beside the "
        f"{min(args.policy_ms):g} ms policy: {met} ({wire:.2f} ms)"
    )


if __name__ == "__main__":
    main()
