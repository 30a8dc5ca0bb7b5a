"""Benchmark of the main job: the bundled policy on the bundled scene, 7 x 7 grid, K = 20.

Measured side by side, each in a fresh process (interpreter start and imports included in
every wall time):

- ``raw``: a plain Python loop over exactly the rollouts the pbs test runs (same positions
  and seeds, from the core's seeding), no pytest; it reports the split of rollout time between
  physics, rendering and policy inference, and what the process paid before its first rollout
  (imports, scenes, policy load; wall and CPU).
- ``n0`` and ``nW``: ``pytest --pbs-grid=N examples/ -n 0`` / ``-n W`` as ``make demo`` runs
  it (analysis with 999 permutations and report files included), for every W of
  ``--workers``.
- ``srv``: ``-n W`` with one shared batching server (``pytest-pbs serve`` on ``--device``,
  started fresh for each measurement; its CPU time is counted) and ``--pbs-policy=ws://...``.
- every mode at each batch size of ``--batches`` (``--pbs-batch=B``: B scenes stepped in
  lockstep per process, one batched forward pass per step).
- ``fixed``: the fixed cost: ``pytest --pbs-grid=2 --pbs-k=1`` (4 rollouts) at ``-n 0`` and
  ``-n W``, and the raw child's time to its first rollout (wall and CPU).

``--against REF`` also measures the tree of git revision REF (exported to a temporary folder),
interleaved run by run with the working tree, so a change is timed before and after on the
same machine minutes apart. ``--device cuda`` runs the policy on the GPU (the examples'
``--pbs-policy-device``).

Beside every wall time: the CPU time (user + system) of the process and all its children
(pytest-xdist workers and the policy server included), so that a busy machine shows as
wall >> CPU / cores; the load average is printed with each run.

Plugin overhead = ``(wall(pytest -n 0) - wall(raw)) / wall(raw)``; speed-up =
``wall(-n 0) / wall(-n W)``; batch speed-up = ``wall(B = 1) / wall(B)`` per mode. Every run
must find the same failures as the first (same seeds); across B the comparison is the FR and
the region.

Usage::

    MUJOCO_GL=egl python benchmarks/main_job.py                # raw, -n 0, -n 2 at B = 1
    python benchmarks/main_job.py --k 4 --modes n0,nW          # the K = 4 job, -n 0 vs -n 2
    python benchmarks/main_job.py --modes nW --batches 1,4,8,16 --repeats 3
    python benchmarks/main_job.py --modes fixed,raw --k 2 --against main --repeats 3
    python benchmarks/main_job.py --device cuda --workers 8,16 --modes nW,srv --batches 16,20
    python benchmarks/main_job.py --modes fixed --pyc-cache /tmp/pbs-pyc   # bytecode cached
    python benchmarks/main_job.py --k 4 --modes n0,nW --batches 8 --timeline  # phases per process
    python benchmarks/main_job.py --modes raw --batches 16 --raw-shards 16 --device cuda

Where ``PYTHONDONTWRITEBYTECODE`` is set, every process compiles all its modules from source
(and pytest re-writes the asserts of every plugin's modules: pytest-pbs's, hypothesis's,
anyio's) instead of reading cached bytecode as an ordinary install does; ``--pyc-cache DIR``
measures with bytecode cached under ``DIR``. Without it, each tree's bytecode is written first
(``scripts/write_bytecode.py examples``, as ``make demo`` does: the package's, and pytest's
rewritten modules; a tree without that script gets ``compileall`` of the package;
``--no-compileall`` leaves it all to every process).

``--timeline`` loads ``benchmarks/timeline_plugin.py`` into every pytest process and prints,
per run, when the workers started testing, finished, and when the controller's session end
and the workers' exit came; ``--raw-shards N`` runs the raw loop in N processes at once (each
on every N-th cell), the ``-n N`` split of the work without pytest; ``--without-plugin NAME``
blocks a pytest plugin in every run (``hypothesispytest``: a dev requirement that imports all
of hypothesis at session end in every process).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = Path("examples") / "checkpoints" / "act_tabletop"
IMAGE_SIZE = 64


def raw_loop(
    grid_n: int,
    k: int,
    seed: int,
    policy_path: Path,
    batch: int = 1,
    launched: float = 0.0,
    device: str = "cpu",
    shard: tuple[int, int] = (0, 1),
) -> dict[str, Any]:
    """Run the main job's rollouts in a plain loop; return counts and the time split.

    Parameters
    ----------
    grid_n, k, seed
        Grid side, rollouts per cell and run seed (as ``--pbs-grid``, ``--pbs-k``,
        ``--pbs-seed``).
    policy_path
        LeRobot checkpoint folder.
    batch
        Scenes stepped in lockstep (each cell's rollouts through ``run_rollouts``).
    launched
        ``time.time()`` when the parent started this process (0: not known); the fixed
        cost before the first rollout is measured from it.
    device
        Torch device of the policy.
    shard
        ``(i, n)``: only the cells whose index (row-major) is ``i`` modulo ``n`` (``--raw-shards``
        runs ``n`` such processes at once, as ``-n n`` runs workers, without pytest).
    """
    t_imports = time.perf_counter()
    from pytest_pbs.core.seeding import cell_positions
    from pytest_pbs.core.workspace import Grid
    from pytest_pbs.policies.lerobot_policy import load_policy
    from pytest_pbs.run.rollout import rollout_jobs, run_rollouts
    from pytest_pbs.sim import load_scene

    start = time.perf_counter()
    feasibility = load_scene("tabletop", cameras=())
    scenes = [load_scene("tabletop", image_size=IMAGE_SIZE) for _ in range(batch)]
    t_scene = time.perf_counter()
    policy = load_policy(policy_path, device=device, scene=scenes[0], num_threads=1)
    t_policy = time.perf_counter()
    grid = Grid(scenes[0].workspace, grid_n)
    setup = time.perf_counter() - start
    totals = {"rollout": 0.0, "sim": 0.0, "render": 0.0, "policy": 0.0}
    n = failures = errors = steps = 0
    outcomes: list[list[Any]] = []
    startup: dict[str, float] = {}
    for row in range(grid_n):
        for col in range(grid_n):
            if (row * grid_n + col) % shard[1] != shard[0]:
                continue
            positions = cell_positions(grid, row, col, k, seed, feasibility.is_feasible)
            if not startup and positions:
                now = time.perf_counter()
                startup = {
                    "imports_s": round(start - t_imports, 2),
                    "scenes_s": round(t_scene - start, 2),
                    "policy_load_s": round(t_policy - t_scene, 2),
                    # CPU of this process (all its threads) up to its first rollout
                    "cpu_to_first_rollout_s": round(time.process_time(), 2),
                }
                if launched:
                    # interpreter start and the module's own imports, then the above
                    startup["to_first_rollout_s"] = round(time.time() - launched, 2)
                    startup["before_imports_s"] = round(
                        startup["to_first_rollout_s"] - (now - t_imports), 2
                    )
            for position, result in zip(
                positions, run_rollouts(scenes, policy, rollout_jobs(positions)), strict=True
            ):
                totals["rollout"] += result.wall_time
                totals["sim"] += result.sim_time
                totals["render"] += result.render_time or 0.0
                totals["policy"] += result.policy_time
                steps += result.steps
                if result.error is not None:
                    errors += 1
                    continue
                n += 1
                failures += int(result.failed)
                outcomes.append([round(position.x, 6), round(position.y, 6), result.failed])
    loop = time.perf_counter() - start
    physics = totals["sim"] - totals["render"]
    # In lockstep the rollouts' wall times overlap: the split is of the summed parts, and
    # "runner" is the rest of the loop (runner bookkeeping and drawing the positions).
    parts = totals["sim"] + totals["policy"]
    other = max(loop - setup - parts, 0.0)
    totals["rollout"] = parts + other
    return {
        "batch": batch,
        "startup_s": startup,
        "rollouts": n + errors,
        "n_rollouts": n + errors,
        "errors": errors,
        "failures": failures,
        "fr": failures / n if n else None,
        "steps": steps,
        "setup_s": round(setup, 2),
        "in_process_s": round(loop, 2),
        "split_s": {
            "physics": round(physics, 2),
            "rendering": round(totals["render"], 2),
            "policy": round(totals["policy"], 2),
            "runner": round(other, 2),
        },
        "split_fraction": {
            name: round(value / totals["rollout"], 3)
            for name, value in (
                ("physics", physics),
                ("rendering", totals["render"]),
                ("policy", totals["policy"]),
                ("runner", other),
            )
        },
        "policy_calls_per_rollout": round(policy.inference_calls / max(n + errors, 1), 2),
        "outcomes": outcomes,
    }


#: ``--pyc-cache``: the folder children write their bytecode to (None: the environment's way).
PYC_CACHE: Path | None = None
#: ``--timeline``: each pytest run records its processes' phases (``timeline_plugin``).
TIMELINE = False
#: ``--without-plugin``: pytest plugins every pytest run blocks (``-p no:NAME``).
BLOCKED_PLUGINS: list[str] = []


def _env(tree: Path) -> dict[str, str]:
    """The environment of a child measuring ``tree``: its code first on the path (and with
    ``--pyc-cache``, bytecode written under that folder and read back from it)."""
    env = dict(os.environ)
    if PYC_CACHE is not None:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(PYC_CACHE)
    env["PYTHONPATH"] = os.pathsep.join([str(tree), *filter(None, [env.get("PYTHONPATH")])])
    return env


def _timed(
    command: list[str], tree: Path, extra_env: dict[str, str] | None = None
) -> tuple[float, float, int, str]:
    """Wall time, CPU time (user + system of the child and its waited-for descendants), exit
    code and output of ``command`` run in ``tree`` (``extra_env`` added to its environment)."""
    env = {**_env(tree), **(extra_env or {})}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, proc.returncode, proc.stdout + proc.stderr


def _proc_cpu(pid: int) -> float:
    """User + system CPU seconds of a running process (all its threads), from /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextlib.contextmanager
def policy_server(tree: Path, policy: Path, device: str, max_batch: int) -> Any:
    """``pytest-pbs serve`` of ``policy`` on 127.0.0.1 (a free port) while the block runs;
    yields ``(address, cpu)`` where ``cpu()`` is the server's CPU time so far."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    command = [
        sys.executable, "-m", "pytest_pbs.cli", "serve", str(policy),
        "--port", str(port), "--device", device, "--max-batch", str(max_batch),
        "--num-threads", "1",
    ]  # fmt: skip
    server = subprocess.Popen(
        command, cwd=tree, env=_env(tree), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    try:
        assert server.stdout is not None
        for line in server.stdout:
            if line.startswith("serving "):
                break
        else:
            raise RuntimeError(f"pytest-pbs serve exited (code {server.wait()})")
        yield f"ws://127.0.0.1:{port}", lambda: _proc_cpu(server.pid)
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def run_pytest(
    tree: Path,
    grid_n: int,
    k: int,
    seed: int,
    workers: int,
    policy: Path | str,
    batch: int = 1,
    device: str = "cpu",
    extra_cpu: Any = None,
) -> dict[str, Any]:
    """Time ``pytest --pbs-grid=N examples/ -n W --pbs-batch=B`` in ``tree``; read its
    report."""
    with tempfile.TemporaryDirectory() as report_dir:
        command = [
            sys.executable,
            "-m",
            "pytest",
            f"--pbs-grid={grid_n}",
            f"--pbs-k={k}",
            f"--pbs-seed={seed}",
            f"--pbs-batch={batch}",
            f"--pbs-policy={policy}",
            "examples/",
            "-n",
            str(workers),
            f"--pbs-report={report_dir}",
            "-p",
            "no:cacheprovider",
            "-q",
        ]
        if device != "cpu":
            command.append(f"--pbs-policy-device={device}")
        for name in BLOCKED_PLUGINS:
            command += ["-p", f"no:{name}"]
        extra_env: dict[str, str] = {}
        timeline_dir = Path(report_dir) / "timeline"
        if TIMELINE:
            timeline_dir.mkdir()
            command += ["-p", "timeline_plugin"]
            extra_env = {
                "PBS_TIMELINE_DIR": str(timeline_dir),
                "PBS_TIMELINE_T0": repr(time.time()),
                "PYTHONPATH": os.pathsep.join(
                    [str(Path(__file__).resolve().parent), _env(tree)["PYTHONPATH"]]
                ),
            }
        cpu_before = extra_cpu() if extra_cpu else 0.0
        wall, cpu, code, output = _timed(command, tree, extra_env)
        if extra_cpu:
            cpu += extra_cpu() - cpu_before
        reports = sorted(Path(report_dir).glob("*.report.json"))
        report = json.loads(reports[0].read_text()) if reports else {}
        timeline = _timeline_summary(timeline_dir) if TIMELINE else None
        rollouts = sorted(Path(report_dir).glob("*.rollouts.jsonl"))
        outcomes = []
        if rollouts:
            for line in rollouts[0].read_text().splitlines():
                row = json.loads(line)
                if "failed" in row and row.get("error") is None:
                    outcomes.append([round(row["x"], 6), round(row["y"], 6), row["failed"]])
    if code not in (0, 1):
        raise RuntimeError(f"pytest -n {workers} did not complete (exit {code}):\n{output[-3000:]}")
    n_rollouts = report.get("n_rollouts") or 0
    return {
        "workers": workers,
        "batch": batch,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "exit_code": code,
        "n_rollouts": n_rollouts,
        "rollouts_per_s": round(n_rollouts / wall, 2),
        "fr": report.get("fr"),
        "scan_p": report.get("scan_p"),
        "timings": report.get("timings", {}),
        "regions": [
            {"cells": r["cells"], "bounds": r["bounds"], "p_in": r["p_in"], "p_out": r["p_out"]}
            for r in report.get("regions", [])
        ],
        "outcomes": outcomes,
        **({"timeline": timeline} if timeline else {}),
    }


def _timeline_summary(folder: Path) -> dict[str, Any]:
    """Where a pytest run's wall time went, from ``timeline_plugin``'s marks: the workers'
    start, their first and last test, the controller's end of session (analysis and reports)
    and the wait for the workers to exit; every process's phases under ``processes``."""
    from timeline_plugin import summarize

    rows = summarize(folder)
    workers = [r for r in rows if r["process"] != "controller"] or rows
    controller = rows[0] if rows and rows[0]["process"] == "controller" else {}

    def span(key: str, pick: Any) -> float | None:
        values = [r[key] for r in workers if key in r]
        return pick(values) if values else None

    return {
        "first_test_s": span("first_test", min),
        "all_testing_s": span("first_test", max),
        "last_test_done_s": span("last_test_done", max),
        "first_worker_done_s": span("last_test_done", min),
        "controller_session_finish_s": controller.get("session_finish"),
        "workers_down_s": controller.get("workers_down"),
        "controller_exit_s": controller.get("exit"),
        "processes": rows,
    }


def _timeline_line(timeline: dict[str, Any]) -> str:
    """One line of :func:`_timeline_summary`: seconds since launch of each phase."""
    names = [
        ("first_test_s", "first test"),
        ("all_testing_s", "all workers testing"),
        ("first_worker_done_s", "first worker done"),
        ("last_test_done_s", "last test done"),
        ("controller_session_finish_s", "controller's session end"),
        ("workers_down_s", "workers down"),
        ("controller_exit_s", "exit"),
    ]
    parts = [f"{label} {timeline[key]:.2f}" for key, label in names if timeline.get(key)]
    return "timeline (s since launch): " + ", ".join(parts)


def _raw_run(args: argparse.Namespace, tree: Path, batch: int) -> dict[str, Any]:
    """The raw loop in a fresh process (interpreter start and imports included); with
    ``--raw-shards N``, N such processes at once, each on every N-th cell, summed."""
    shards = max(int(args.raw_shards), 1)
    with tempfile.TemporaryDirectory() as tmp:
        outs = [Path(tmp) / f"raw{i}.json" for i in range(shards)]
        commands = [
            [
                sys.executable,
                str(Path(__file__).resolve()),
                f"--grid={args.grid}",
                f"--k={args.k}",
                f"--seed={args.seed}",
                f"--policy={args.policy}",
                f"--batches={batch}",
                f"--device={args.device}",
                f"--raw-only={out}",
                f"--launched={time.time()!r}",
                f"--shard={i}/{shards}",
            ]
            for i, out in enumerate(outs)
        ]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        children = [
            subprocess.Popen(
                command,
                cwd=tree,
                env=_env(tree),
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            for command in commands
        ]
        outputs = [child.communicate()[0] for child in children]
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        for child, output in zip(children, outputs, strict=True):
            if child.returncode != 0:
                raise RuntimeError(f"raw loop failed:\n{output[-3000:]}")
        parts: list[dict[str, Any]] = [json.loads(out.read_text()) for out in outs]
    raw = parts[0]
    if shards > 1:
        raw = _sum_shards(parts)
    raw["wall_s"] = round(wall, 2)
    raw["cpu_s"] = round((after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), 2)
    raw["rollouts_per_s"] = round(raw["rollouts"] / wall, 2)
    return raw


def _sum_shards(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """One raw result from the shards' (counts and time splits summed; each shard's loop time
    and start-up kept under ``shards``)."""
    total: dict[str, Any] = {"batch": parts[0]["batch"], "startup_s": parts[0]["startup_s"]}
    for key in ("rollouts", "n_rollouts", "errors", "failures", "steps"):
        total[key] = sum(int(p[key]) for p in parts)
    n = total["rollouts"] - total["errors"]
    total["fr"] = total["failures"] / n if n else None
    split = {k: round(sum(p["split_s"][k] for p in parts), 2) for k in parts[0]["split_s"]}
    whole = sum(split.values()) or 1.0
    total["split_s"] = split
    total["split_fraction"] = {k: round(v / whole, 3) for k, v in split.items()}
    total["outcomes"] = sorted(o for p in parts for o in p["outcomes"])
    calls = sum(p["policy_calls_per_rollout"] * p["rollouts"] for p in parts)
    total["policy_calls_per_rollout"] = round(calls / max(total["rollouts"], 1), 2)
    total["shards"] = [
        {"in_process_s": p["in_process_s"], "setup_s": p["setup_s"], "split_s": p["split_s"]}
        for p in parts
    ]
    return total


def _median(measured: list[dict[str, Any]]) -> dict[str, Any]:
    ordered = sorted(measured, key=lambda r: float(r["wall_s"]))
    median = dict(ordered[(len(ordered) - 1) // 2])  # the lower one for an even count
    median["wall_s_all"] = [r["wall_s"] for r in measured]
    median["cpu_s_all"] = [r["cpu_s"] for r in measured]
    return median


def _same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return sorted(map(tuple, a["outcomes"])) == sorted(map(tuple, b["outcomes"]))


def _region_cells(run: dict[str, Any]) -> list[list[list[int]]]:
    return [sorted(map(list, r["cells"])) for r in run.get("regions", [])]


def _export(ref: str, into: Path) -> Path:
    """The tree of git revision ``ref`` in ``into`` (``git archive``), for ``--against``."""
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", "--format=tar", ref],
        capture_output=True,
        check=True,
    ).stdout
    into.mkdir(parents=True, exist_ok=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def _load() -> str:
    return "load {:.1f} {:.1f} {:.1f}".format(*os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--k", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", default="2", help="comma list of -n W values, e.g. 8,16")
    parser.add_argument("--policy", type=Path, default=CHECKPOINT)
    parser.add_argument(
        "--modes", default="raw,n0,nW", help="comma list of raw, n0, nW, srv, fixed"
    )
    parser.add_argument(
        "--batches", default="1", help="comma list of --pbs-batch values, e.g. 1,4,8,16"
    )
    parser.add_argument("--device", default="cpu", help="torch device of the policy (cuda)")
    parser.add_argument("--server-batch", type=int, default=64, help="serve --max-batch")
    parser.add_argument(
        "--against",
        default=None,
        help="also measure this git revision's tree (or this folder's), interleaved",
    )
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument(
        "--repeats", type=int, default=1, help="interleaved runs of every mode; medians compared"
    )
    parser.add_argument(
        "--pyc-cache",
        type=Path,
        default=None,
        help="children write bytecode under this folder (PYTHONPYCACHEPREFIX) instead of "
        "compiling every module, and pytest re-writing every plugin module's asserts, in "
        "each process as PYTHONDONTWRITEBYTECODE=1 makes them; untimed warm-up runs fill it",
    )
    parser.add_argument(
        "--timeline",
        action="store_true",
        help="record when every pytest process reached each phase (benchmarks/timeline_plugin.py)"
        " and print where each run's wall time went",
    )
    parser.add_argument(
        "--without-plugin",
        action="append",
        default=[],
        metavar="NAME",
        help="block this pytest plugin in every pytest run (-p no:NAME), e.g. hypothesispytest: "
        "hypothesis (a dev requirement, not the product's) imports all of itself at session end "
        "in every process",
    )
    parser.add_argument(
        "--raw-shards",
        type=int,
        default=1,
        metavar="N",
        help="raw mode: N processes at once, each on every N-th cell (the -n N split of the "
        "work without pytest: what the processes slow each other down by)",
    )
    parser.add_argument(
        "--no-compileall",
        action="store_true",
        help="without --pyc-cache, do not write each tree's bytecode first as make does "
        "(where PYTHONDONTWRITEBYTECODE is set, every process then compiles it from source)",
    )
    parser.add_argument("--shard", default="0/1", help=argparse.SUPPRESS)
    parser.add_argument("--raw-only", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--launched", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    batches = [int(b) for b in str(args.batches).split(",") if b]
    workers = [int(w) for w in str(args.workers).split(",") if w]

    if args.raw_only is not None:  # the child process of the raw measurement
        index, count = (int(v) for v in str(args.shard).split("/"))
        result = raw_loop(
            args.grid, args.k, args.seed, args.policy, batches[0], args.launched, args.device,
            (index, count),
        )  # fmt: skip
        args.raw_only.write_text(json.dumps(result))
        return 0

    modes = set(args.modes.split(","))
    global PYC_CACHE, TIMELINE
    TIMELINE = bool(args.timeline)
    BLOCKED_PLUGINS[:] = list(args.without_plugin)
    if args.pyc_cache is not None:
        PYC_CACHE = args.pyc_cache.resolve()
    elif os.environ.get("PYTHONDONTWRITEBYTECODE"):
        print(
            "note: PYTHONDONTWRITEBYTECODE is set: every process compiles its modules afresh "
            "(see --pyc-cache)",
            flush=True,
        )
    results: dict[str, Any] = {
        "grid": args.grid, "k": args.k, "seed": args.seed, "device": args.device,
    }  # fmt: skip
    runs: dict[str, list[dict[str, Any]]] = {}
    scratch = Path(tempfile.mkdtemp(prefix="pbs-main-job-"))
    trees: list[tuple[str, Path]] = [("", REPO)]
    if args.against and Path(args.against).is_dir():  # a tree on disk (no git where it runs)
        trees.insert(0, (f"{args.against}:", Path(args.against).resolve()))
    elif args.against:
        trees.insert(0, (f"{args.against}:", _export(args.against, scratch / "against")))

    if PYC_CACHE is None and not args.no_compileall:
        for _label, tree in trees:  # as make demo does before it runs pytest
            writer = tree / "scripts" / "write_bytecode.py"
            if writer.is_file():
                command = [sys.executable, str(writer), "examples"]
            else:  # a tree from before that script
                command = [sys.executable, "-m", "compileall", "-q", "pytest_pbs"]
            subprocess.run(command, cwd=tree, env=_env(tree), check=True, stdout=subprocess.DEVNULL)

    def note(key: str, res: dict[str, Any]) -> None:
        res["load"] = os.getloadavg()[0]
        runs.setdefault(key, []).append(res)

    try:
        if PYC_CACHE is not None:  # fill the bytecode cache, untimed
            for _label, tree in trees:
                for w in (0, *workers):
                    run_pytest(tree, 2, 1, args.seed, w, args.policy, 1, args.device)
        # Alternate the modes (and trees) run by run: this machine's speed drifts by 10-20%
        # over minutes (other tenants), so each one's median over interleaved runs is compared.
        for repeat in range(1, args.repeats + 1):
            for label, tree in trees:
                if "fixed" not in modes:
                    continue
                for w in (0, *workers):
                    res = run_pytest(tree, 2, 1, args.seed, w, args.policy, 1, args.device)
                    note(f"{label}fixed_n{w}", res)
                    print(
                        f"[{repeat}] {label}fixed cost, pytest --pbs-grid=2 --pbs-k=1 -n {w}: "
                        f"{res['wall_s']:6.1f} s wall  {res['cpu_s']:6.1f} s CPU  ({_load()})",
                        flush=True,
                    )
            for batch in batches:
                for label, tree in trees:
                    if "raw" in modes:
                        raw = _raw_run(args, tree, batch)
                        note(f"{label}raw_b{batch}", raw)
                        print(
                            f"[{repeat}] {label}raw loop   B={batch:<2}: {raw['wall_s']:7.1f} s "
                            f"wall {raw['cpu_s']:7.1f} s CPU  {raw['rollouts']} rollouts  "
                            f"{raw['rollouts_per_s']:.2f} rollouts/s  FR {raw['fr']:.3f}  "
                            f"split {raw['split_fraction']}  "
                            f"before first rollout {raw['startup_s']}  ({_load()})",
                            flush=True,
                        )
                        for i, part in enumerate(raw.get("shards", [])):
                            print(
                                f"      shard {i}: loop {part['in_process_s']} s, setup "
                                f"{part['setup_s']} s, split {part['split_s']}",
                                flush=True,
                            )
                    plan = [("n0", 0)] if "n0" in modes else []
                    plan += [("nW", w) for w in workers if "nW" in modes]
                    plan += [("srv", w) for w in workers if "srv" in modes]
                    for mode, w in plan:
                        if mode == "srv":
                            with policy_server(
                                tree, args.policy, args.device, args.server_batch
                            ) as (address, server_cpu):
                                res = run_pytest(
                                    tree, args.grid, args.k, args.seed, w, address, batch,
                                    args.device, server_cpu,
                                )  # fmt: skip
                            key = f"{label}pytest_n{w}_b{batch}_server"
                        else:
                            res = run_pytest(
                                tree, args.grid, args.k, args.seed, w, args.policy, batch,
                                args.device,
                            )  # fmt: skip
                            key = f"{label}pytest_n{w}_b{batch}"
                        note(key, res)
                        print(
                            f"[{repeat}] {label}pytest -n {w}{' +server' if mode == 'srv' else ''}"
                            f" B={batch:<2}: {res['wall_s']:7.1f} s wall "
                            f"{res['cpu_s']:7.1f} s CPU  {res['n_rollouts']} rollouts  "
                            f"{res['rollouts_per_s']:.2f} rollouts/s  FR {res['fr']}  "
                            f"scan p {res['scan_p']}  regions {_region_cells(res)}  "
                            f"exit {res['exit_code']}  ({_load()})",
                            flush=True,
                        )
                        if res.get("timeline"):
                            print(f"      {_timeline_line(res['timeline'])}", flush=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    for key, measured in runs.items():
        results[key] = _median(measured)
    print(f"\nmedians over {args.repeats} interleaved repeat(s) (wall s / CPU s of all processes):")
    for key, value in results.items():
        if isinstance(value, dict):
            print(
                f"  {key:<34} {value['wall_s']:7.1f} / {value['cpu_s']:7.1f}"
                f"  {value.get('rollouts_per_s', 0):6.2f} rollouts/s  FR {value.get('fr')}"
            )
    comparisons: dict[str, Any] = {}
    for label, _tree in trees:
        _compare(results, comparisons, label, batches, workers)
    if args.against:
        _compare_trees(results, comparisons, f"{args.against}:")
    results["comparisons"] = comparisons
    if args.json is not None:
        for value in results.values():
            if isinstance(value, dict):
                value.pop("outcomes", None)
        results["repeats"] = args.repeats
        results["load_average"] = os.getloadavg()
        args.json.write_text(json.dumps(results, indent=1))
    return 0


def _compare(
    results: dict[str, Any],
    comparisons: dict[str, Any],
    label: str,
    batches: list[int],
    workers: list[int],
) -> None:
    """Print and store the ratios within one tree: plugin overhead, -n W vs -n 0, B vs B1."""
    b0 = batches[0]
    raw_res = results.get(f"{label}raw_b{b0}")
    n0 = results.get(f"{label}pytest_n0_b{b0}")
    if raw_res and n0:
        overhead = (n0["wall_s"] - raw_res["wall_s"]) / raw_res["wall_s"]
        comparisons[f"{label}plugin_overhead"] = round(overhead, 4)
        comparisons[f"{label}same_outcomes_raw_vs_pytest"] = same = _same(raw_res, n0)
        print(
            f"{label}plugin overhead (pytest -n 0 vs raw loop, B={b0}): {overhead:+.1%}; "
            f"same: {same}"
        )
    for batch in batches:
        n0 = results.get(f"{label}pytest_n0_b{batch}")
        for w in workers:
            for suffix in ("", "_server"):
                nw = results.get(f"{label}pytest_n{w}_b{batch}{suffix}")
                if not (n0 and nw and w):
                    continue
                speedup = n0["wall_s"] / nw["wall_s"]
                comparisons[f"{label}speedup_n{w}{suffix}_vs_n0_b{batch}"] = round(speedup, 3)
                same = _same(n0, nw)
                comparisons[f"{label}same_outcomes_n0_vs_n{w}{suffix}_b{batch}"] = same
                print(
                    f"{label}B={batch}: speed-up -n {w}{suffix.replace('_', ' +')} vs -n 0: "
                    f"{speedup:.2f}x wall (CPU {n0['cpu_s']:.1f} vs {nw['cpu_s']:.1f} s); "
                    f"same outcomes: {same}"
                )
    prefixes = ["raw", "pytest_n0"] + [f"pytest_n{w}{s}" for w in workers for s in ("", "@srv")]
    for prefix in prefixes:

        def key(batch: int, prefix: str = prefix) -> str:
            if prefix.endswith("@srv"):
                return f"{label}{prefix[:-4]}_b{batch}_server"
            return f"{label}{prefix}_b{batch}"

        first = results.get(key(b0))
        for batch in batches[1:]:
            other = results.get(key(batch))
            if not (first and other):
                continue
            ratio = first["wall_s"] / other["wall_s"]
            cpu_ratio = first["cpu_s"] / other["cpu_s"]
            d_fr = (other["fr"] or 0.0) - (first["fr"] or 0.0)
            same_region = _region_cells(first) == _region_cells(other)
            comparisons[f"{key(batch)}_vs_b{b0}"] = {
                "speedup": round(ratio, 3),
                "cpu_ratio": round(cpu_ratio, 3),
                "fr_difference": round(d_fr, 4),
                "same_region": same_region,
                "same_outcomes": _same(first, other),
            }
            print(
                f"{key(batch)} vs B={b0}: {ratio:.2f}x wall, {cpu_ratio:.2f}x CPU "
                f"({first['wall_s']:.1f} -> {other['wall_s']:.1f} s; CPU {first['cpu_s']:.1f} "
                f"-> {other['cpu_s']:.1f} s); FR {d_fr:+.3f}; same region: {same_region}; "
                f"same outcomes rollout by rollout: {_same(first, other)}"
            )


def _compare_trees(results: dict[str, Any], comparisons: dict[str, Any], label: str) -> None:
    """Print and store working tree vs ``--against`` tree, per measurement."""
    for key, value in list(results.items()):
        if not key.startswith(label) or not isinstance(value, dict):
            continue
        ours = results.get(key[len(label) :])
        if not isinstance(ours, dict):
            continue
        wall, cpu = value["wall_s"] / ours["wall_s"], value["cpu_s"] / ours["cpu_s"]
        comparisons[f"{key[len(label) :]}_vs_{label[:-1]}"] = {
            "wall_ratio": round(wall, 3),
            "cpu_ratio": round(cpu, 3),
            "same_outcomes": _same(value, ours),
        }
        extra = ""
        before, after = value.get("startup_s"), ours.get("startup_s")
        if before and after:
            extra = (
                f"; to first rollout {before.get('to_first_rollout_s')} -> "
                f"{after.get('to_first_rollout_s')} s wall, "
                f"{before.get('cpu_to_first_rollout_s')} -> "
                f"{after.get('cpu_to_first_rollout_s')} s CPU"
            )
        name = key[len(label) :]
        print(
            f"{name}: {label[:-1]} {value['wall_s']:.1f} s / {value['cpu_s']:.1f} s CPU"
            f" -> working tree {ours['wall_s']:.1f} s / {ours['cpu_s']:.1f} s CPU: "
            f"{wall:.2f}x wall, {cpu:.2f}x CPU; same outcomes: {_same(value, ours)}{extra}"
        )


if __name__ == "__main__":
    sys.exit(main())
