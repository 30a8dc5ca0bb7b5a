"""Throughput of one served bundled policy against 1, 2, 4, 8 clients, batched and not.

Run: ``.venv/bin/python benchmarks/serve_throughput.py [--seconds 3] [--repeats 2]
[--clients 1 2 4 8] [--device cpu] [--num-threads 1]``

Two ``pytest-pbs serve examples/checkpoints/act_tabletop`` processes, one with
``--max-batch 1`` (one request at a time, as openpi's server) and one with ``--max-batch 8
--max-wait-ms W``, both up for the whole run. For each client count, ``C`` client threads in
this process (each its own websocket, a tabletop-shaped 64 px observation, one ACT chunk of
10 actions per request) send requests back to back for ``--seconds``; the cells run
interleaved (clients x mode, repeated ``--repeats`` times) so machine drift hits both modes
alike. Printed side by side: chunks per second (median over repeats), the batched / unbatched
ratio, and each server process's CPU seconds per chunk (from ``/proc``), beside wall time.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "examples" / "checkpoints" / "act_tabletop"


def _cpu_seconds(pid: int) -> float:
    """utime + stime of process ``pid`` (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _start_server(max_batch: int, max_wait_ms: float, device: str, threads: int) -> Any:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pytest_pbs.cli",
            "serve",
            str(BUNDLED),
            "--port",
            "0",
            "--max-batch",
            str(max_batch),
            "--max-wait-ms",
            str(max_wait_ms),
            "--device",
            device,
            "--num-threads",
            str(threads),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env,
    )
    assert proc.stdout is not None
    for line in proc.stdout:  # lerobot may print before the server's own line
        if line.startswith("serving ") and " at ws://" in line:
            return proc, line.split(" at ")[1].split()[0]
    proc.kill()
    raise SystemExit("pytest-pbs serve exited before it served")


def _observation(rng: np.random.Generator) -> dict[str, Any]:
    return {
        "observation/front": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
        "observation/state": rng.random(4),
        "prompt": "put the red cube in the bowl",
    }


def _run_cell(uri: str, clients: int, seconds: float) -> int:
    """Chunks answered to ``clients`` concurrent clients in ``seconds``."""
    from pytest_pbs.policies.remote import RemotePolicy

    policies = [RemotePolicy(uri, action_dim=4, replan_steps=1) for _ in range(clients)]
    for p in policies:
        assert "capabilities" in p.metadata  # connect before the clock starts
    counts = [0] * clients
    stop = time.perf_counter() + seconds

    def loop(i: int) -> None:
        rng = np.random.default_rng(i)
        while time.perf_counter() < stop:
            policies[i].infer(_observation(rng))
            counts[i] += 1

    threads = [threading.Thread(target=loop, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for p in policies:
        p.close()
    return sum(counts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--max-wait-ms", type=float, default=2.0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--num-threads", type=int, default=1)
    args = parser.parse_args()

    servers = {
        "unbatched": _start_server(1, 0.0, args.device, args.num_threads),
        "batched": _start_server(8, args.max_wait_ms, args.device, args.num_threads),
    }
    rates: dict[tuple[str, int], list[float]] = {}
    cpu: dict[tuple[str, int], list[float]] = {}
    wall0 = time.perf_counter()
    try:
        for _, uri in servers.values():
            _run_cell(uri, 1, 0.5)  # warm up
        for _ in range(args.repeats):
            for clients in args.clients:
                for mode, (proc, uri) in servers.items():
                    before = _cpu_seconds(proc.pid)
                    t0 = time.perf_counter()
                    done = _run_cell(uri, clients, args.seconds)
                    wall = time.perf_counter() - t0
                    rates.setdefault((mode, clients), []).append(done / wall)
                    cpu.setdefault((mode, clients), []).append(
                        (_cpu_seconds(proc.pid) - before) / max(done, 1)
                    )
    finally:
        for proc, _ in servers.values():
            proc.terminate()
            proc.wait(timeout=10)
    wall = time.perf_counter() - wall0
    print(
        f"bundled ACT (64 px, 10-action chunks), device {args.device}, {args.num_threads} torch "
        f"thread(s) per server, {args.seconds:g} s per cell, {args.repeats} interleaved repeats, "
        f"batched: max batch 8, max wait {args.max_wait_ms:g} ms; wall {wall:.0f} s"
    )
    print(
        f"{'clients':>7} {'unbatched chunks/s':>19} {'batched chunks/s':>17} {'ratio':>6} "
        f"{'unbatched CPU ms/chunk':>23} {'batched CPU ms/chunk':>21}"
    )
    for clients in args.clients:
        u = statistics.median(rates[("unbatched", clients)])
        b = statistics.median(rates[("batched", clients)])
        cu = statistics.median(cpu[("unbatched", clients)]) * 1000
        cb = statistics.median(cpu[("batched", clients)]) * 1000
        print(f"{clients:>7} {u:>19.1f} {b:>17.1f} {b / u:>6.2f} {cu:>23.1f} {cb:>21.1f}")


if __name__ == "__main__":
    main()
