"""Train the bundled LIBERO policy: LeRobot's ACT (vision + state) on scripted-expert demos.

The recipe (every stage seeded; see examples/libero/README.md for the numbers it gave):

1. ``collect`` -- ``collect_libero_demos.py``: 50 successful expert episodes of libero_spatial
   task 0 from init state 0, the other black bowl (the distractor) always out of the way,
   ``agentview`` at 64 px, as a LeRobotDataset.
2. ``export`` -- the dataset read back through lerobot's API into one ``.npz`` (uint8 images,
   8-d states, 7-d actions, episode index, the dataset's normalisation stats).
3. ``train`` -- ``lerobot.policies.act.ACTPolicy`` (``train --device cuda`` on a GPU machine):
   ResNet-18 from scratch (no pretrained weights offline), ``dim_model`` 128, two encoder
   layers and one decoder layer, chunks of 20, 10 actions executed per chunk, L1 loss, AdamW,
   batch 64, random-shift augmentation of 4 px; ``--time-budget`` fits the step count to the
   time there is (``--shard`` writes fp16 shards of <= 12 MB for machines that return small
   files).
4. ``package`` -- fp16 weights plus the pre/post-processors (the dataset stats) in a
   ``save_pretrained`` folder, loaded offline with ``load_policy`` / ``--pbs-policy``
   (``examples/train_policy.py``'s packaging, shared).
5. ``evaluate`` -- held-out success: fresh placements from the demos' rule (another seed) and
   the distractor removed.

Run from the LIBERO venv (``make setup-libero``: LIBERO with torch and lerobot)::

    MUJOCO_GL=egl .venv-libero/bin/python examples/libero/train_libero_policy.py all \\
        --work .pbs/libero-train --out examples/libero/checkpoints/act_libero_spatial0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from collect_libero_demos import (  # type: ignore[import-not-found]  # noqa: E402
    CAMERA,
    IMAGE_SIZE,
    MIN_OBJECT_DISTANCE,
    MIN_PATH_DISTANCE,
    PICK_JITTER,
    REPO_ID,
    SUITE,
    TASK_ID,
    add_rule_arguments,
    collect,
    demo_placements,
)
from train_policy import package  # type: ignore[import-not-found]  # noqa: E402

IMAGE_KEY = f"observation.images.{CAMERA}"
STATE_KEY = "observation.state"
ACTION_KEY = "action"

#: Model and optimisation settings of the bundled LIBERO checkpoint (trained on one GPU;
#: ``--time-budget`` fits the step count to the time there is).
DEFAULTS: dict[str, Any] = {
    "chunk_size": 20,
    "n_action_steps": 10,
    "dim_model": 128,
    "n_heads": 8,
    "dim_feedforward": 512,
    "n_encoder_layers": 2,
    "n_decoder_layers": 1,
    "use_vae": False,
    "dropout": 0.1,
    "lr": 2e-4,
    "weight_decay": 1e-4,
    "batch_size": 64,
    "steps": 40000,
    "grad_clip": 10.0,
    "shift": 4,
}


def collect_shards(
    work: Path,
    episodes: int,
    shards: int,
    seed: int = 0,
    min_object_distance: float = MIN_OBJECT_DISTANCE,
    min_path_distance: float = MIN_PATH_DISTANCE,
) -> list[Path]:
    """Collect ``episodes`` demos as ``shards`` datasets at once (one process each, seeds
    ``seed .. seed + shards - 1``, ``work/demos-<seed>``), each resumable on its own.

    Parameters
    ----------
    work
        Working folder.
    episodes
        Successful episodes in total (split evenly).
    shards
        Processes (one per core is the most that helps).
    seed
        Seed of the first shard.
    min_object_distance, min_path_distance
        The demonstrations' placement rule (``collect_libero_demos.out_of_the_way``).
    """
    import subprocess

    roots = [work / f"demos-{seed + i}" for i in range(shards)]
    per_shard = -(-episodes // shards)
    script = HERE / "collect_libero_demos.py"
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                str(script),
                *("--root", str(root), "--seed", str(seed + i)),
                *("--episodes", str(per_shard), "--resume"),
                *("--min-object-distance", str(min_object_distance)),
                *("--min-path-distance", str(min_path_distance)),
            ]
        )
        for i, root in enumerate(roots)
    ]
    codes = [p.wait() for p in procs]
    if any(codes):
        raise SystemExit(f"a collection shard failed (exit codes {codes}); rerun to resume")
    return roots


def merge_shards(roots: list[Path], out: Path, repo_id: str = REPO_ID) -> Path:
    """One LeRobotDataset at ``out`` from the shard datasets (lerobot's ``aggregate_datasets``).

    Parameters
    ----------
    roots
        Shard dataset folders, in order.
    out
        The merged dataset's folder (must not exist).
    repo_id
        Repo id of the shards and of the merged dataset.
    """
    from lerobot.datasets.aggregate import aggregate_datasets

    aggregate_datasets([repo_id] * len(roots), repo_id, roots=roots, aggr_root=out)
    records = [json.loads((r / "pbs_collection.json").read_text()) for r in roots]
    merged = {
        "shards": records,
        "episodes": sum(r["episodes"] for r in records),
        "failed": sum(r["failed"] for r in records),
        "rejected": sum(r["rejected"] for r in records),
        "frames": int(json.loads((out / "meta" / "info.json").read_text())["total_frames"]),
    }
    (out / "pbs_collection.json").write_text(json.dumps(merged, indent=1))
    return out


#: Smallest action std the normaliser divides by. The expert's orientation deltas only hold
#: the gripper's orientation: their std is 0.003-0.04, and divided by that their jitter would
#: dominate ACT's L1 loss (measured: a loss floor near 0.5 with the position and gripper
#: columns still unlearnt).
ACTION_STD_FLOOR = 0.05


def floor_action_std(stats: dict[str, np.ndarray]) -> None:
    """Raise the action std of the stats (``stats::action::std``) to :data:`ACTION_STD_FLOOR`."""
    key = f"stats::{ACTION_KEY}::std"
    stats[key] = np.maximum(stats[key], ACTION_STD_FLOOR).astype(np.float32)


def export_arrays(root: Path, npz: Path, repo_id: str = REPO_ID) -> dict[str, Any]:
    """Read the LeRobotDataset at ``root`` (lerobot's API) and save frames and stats to ``npz``.

    Parameters
    ----------
    root
        Dataset folder written by ``collect_libero_demos.py``.
    npz
        Output file (compressed).
    repo_id
        The dataset's repo id.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from pytest_pbs.mitigation.data import read_frames

    dataset = LeRobotDataset(repo_id, root=root)
    arrays = read_frames(root, repo_id)
    stats: dict[str, np.ndarray] = {}
    for key in (IMAGE_KEY, STATE_KEY, ACTION_KEY):
        for name in ("mean", "std", "min", "max"):
            stats[f"stats::{key}::{name}"] = np.asarray(dataset.meta.stats[key][name], np.float32)
    floor_action_std(stats)
    npz.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        npz,
        images=arrays.images[IMAGE_KEY],
        states=arrays.states,
        actions=arrays.actions,
        episodes=arrays.episodes,
        fps=np.int64(dataset.fps),
        **stats,
    )
    return {"frames": arrays.n, "episodes": int(arrays.episodes.max()) + 1}


def train(
    npz: Path,
    out: Path,
    seed: int = 0,
    settings: dict[str, Any] | None = None,
    device: str = "cpu",
    threads: int | None = 2,
    time_budget: float | None = None,
    max_seconds: float | None = None,
    init: Path | None = None,
    shard: bool = False,
) -> dict[str, Any]:
    """Train ACT on ``npz`` (CPU or CUDA); write the raw fp32 policy to ``out``.

    The loop and the configuration are the tabletop trainer's (:func:`train_policy.train`)
    with this task's camera key, :data:`DEFAULTS` and the random-shift augmentation.

    Parameters
    ----------
    npz
        Output of :func:`export_arrays`.
    out
        Folder for ``policy.save_pretrained``.
    seed
        Seeds torch, the batch sampler and the augmentation.
    settings
        Overrides of :data:`DEFAULTS`.
    device
        ``"cpu"`` or ``"cuda"``.
    threads
        ``torch.set_num_threads`` on CPU.
    time_budget
        Fit the run into about this many seconds (see :func:`train_policy.train`).
    max_seconds
        Safety stop: end early after this many seconds (the summary says so).
    init
        A raw output of an earlier run to continue from.
    shard
        Write fp16 shards of at most 12 MB instead of the fp32 file (the GPU machine's
        file-size limit); ``package`` reads either.
    """
    from train_policy import train as train_act  # type: ignore[import-not-found]

    cfg = dict(DEFAULTS, **(settings or {}))
    return train_act(  # type: ignore[no-any-return]
        npz,
        out,
        device=device,
        seed=seed,
        settings=cfg,
        log_every=250,
        threads=threads,
        shard=shard,
        max_seconds=max_seconds,
        time_budget=time_budget,
        shift=cfg["shift"],
        init=init,
        image_key=IMAGE_KEY,
        defaults=DEFAULTS,
    )


def train_in_segments(
    npz: Path,
    work: Path,
    segments: int,
    seed: int = 0,
    settings: dict[str, Any] | None = None,
    threads: int | None = 1,
    init: Path | None = None,
) -> dict[str, Any]:
    """:func:`train` as ``segments`` runs of ``steps / segments`` steps, each continuing from the
    last (``work/raw-seg<i>``), so that a stopped CPU run resumes at the last finished segment.

    Segment ``i`` starts from the learning rate of a cosine schedule over the whole run at its
    first step (and decays to that at its last within the segment); each restarts AdamW's
    moment estimates. The final segment's folder is copied to ``work/raw``.

    Parameters
    ----------
    npz, seed, settings, threads
        As for :func:`train` (``settings["steps"]`` is the whole run's).
    work
        Working folder.
    segments
        Number of segments.
    init
        A raw output or checkpoint folder to start the first segment from.
    """
    import math
    import shutil

    cfg = dict(DEFAULTS, **(settings or {}))
    total, lr = int(cfg["steps"]), float(cfg["lr"])
    per = -(-total // segments)
    previous = init
    summary: dict[str, Any] = {}
    for i in range(segments):
        out = work / f"raw-seg{i}"
        if (out / "train_summary.json").is_file():
            previous = out
            summary = json.loads((out / "train_summary.json").read_text())
            print(f"segment {i}: done already ({out})", flush=True)
            continue
        start_lr = 0.1 * lr + 0.9 * lr * 0.5 * (1 + math.cos(math.pi * i / segments))
        part = dict(cfg, steps=per, lr=start_lr)
        print(f"segment {i}: {per} steps from lr {start_lr:.2e}", flush=True)
        summary = train(npz, out, seed + i, part, threads=threads, init=previous)
        previous = out
    final = work / "raw"
    if final.exists():
        shutil.rmtree(final)
    assert previous is not None
    shutil.copytree(previous, final)
    summary = dict(summary, segments=segments, total_steps=per * segments)
    (final / "train_summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def clopper_pearson(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a success rate, from scipy's binomial test."""
    from scipy.stats import binomtest

    ci = binomtest(successes, n).proportion_ci(confidence_level=level, method="exact")
    return (round(float(ci.low), 4), round(float(ci.high), 4))


def _rate(results: list[Any]) -> dict[str, Any]:
    wins = sum(bool(r.success) for r in results)
    errors = sum(r.error is not None for r in results)
    n = len(results) - errors
    return {
        "successes": wins,
        "episodes": n,
        "errors": errors,
        "success_rate": round(wins / n, 4) if n else None,
        "ci95": clopper_pearson(wins, n) if n else None,
    }


def evaluate(
    checkpoint: Path,
    episodes: int = 30,
    seed: int = 12345,
    removed: int = 10,
    other_init_states: int = 0,
    pick_jitter: tuple[float, float] = PICK_JITTER,
    min_object_distance: float = MIN_OBJECT_DISTANCE,
    min_path_distance: float = MIN_PATH_DISTANCE,
) -> dict[str, Any]:
    """Held-out success: the distractor out of the way (fresh draws of the demos' rule),
    removed, and (optionally) on the task's other init states, with Clopper-Pearson intervals.

    Parameters
    ----------
    checkpoint
        The packaged checkpoint folder.
    episodes
        Rollouts with the distractor out of the way (placements and seeds the demos never used).
    seed
        Seed of the held-out placement stream (the demos used 0 and 1).
    removed
        Rollouts with the distractor removed (seeds ``seed .. seed + removed - 1``: the object
        to pick is jittered differently in each).
    other_init_states
        Rollouts with the distractor removed from init states ``seed % 50``, ``...`` of the
        task (its other official layouts; the policy saw init state 0 only).
    pick_jitter
        The scene's jitter of the object to pick (the training data's).
    min_object_distance, min_path_distance
        The demonstrations' placement rule (``collect_libero_demos.out_of_the_way``).
    """
    from pytest_pbs.policies.lerobot import load_policy
    from pytest_pbs.run.rollout import run_rollout
    from pytest_pbs.sim import load_scene

    settings = dict(
        suite=SUITE,
        task_id=TASK_ID,
        cameras=(CAMERA,),
        image_size=IMAGE_SIZE,
        pick_jitter=pick_jitter,
    )
    scene = load_scene("libero", **settings)
    policy = load_policy(checkpoint, scene=scene, num_threads=1)
    start, cpu0 = time.perf_counter(), time.process_time()
    try:
        draws = demo_placements(scene, seed, min_object_distance, min_path_distance)
        far = [run_rollout(scene, policy, next(draws)[:2], seed=seed + i) for i in range(episodes)]
        gone = [run_rollout(scene, policy, None, seed=seed + i) for i in range(removed)]
    finally:
        scene.close()
    result: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "pick_jitter": list(pick_jitter),
        "seed": seed,
        "rule": {
            "min_object_distance": min_object_distance,
            "min_path_distance": min_path_distance,
        },
        "out_of_the_way": _rate(far),
        "removed": _rate(gone),
        "placements": [[r.x, r.y, bool(r.success), r.steps] for r in far],
    }
    if other_init_states:
        scene = load_scene("libero", **settings, init_state=None)
        try:
            others = [
                run_rollout(scene, policy, None, seed=seed + i) for i in range(other_init_states)
            ]
        finally:
            scene.close()
        result["other_init_states"] = _rate(others)
    result["wall_s"] = round(time.perf_counter() - start, 1)
    result["cpu_s"] = round(time.process_time() - cpu0, 1)
    return result


def main(argv: list[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    stages = ["collect", "export", "train", "package", "evaluate", "all"]
    parser.add_argument("stage", choices=stages)
    parser.add_argument("--work", type=Path, default=Path(".pbs/libero-train"))
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--shards", type=int, default=2, help="collection processes")
    parser.add_argument("--steps", type=int, default=DEFAULTS["steps"])
    parser.add_argument("--batch-size", type=int, default=DEFAULTS["batch_size"])
    parser.add_argument("--lr", type=float, default=DEFAULTS["lr"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="cpu or cuda (the train stage)")
    parser.add_argument(
        "--time-budget", type=float, default=None, help="fit training into about this many s"
    )
    parser.add_argument("--shift", type=int, default=DEFAULTS["shift"])
    parser.add_argument(
        "--shard", action="store_true", help="write fp16 shards of <= 12 MB (GPU machine)"
    )
    parser.add_argument("--max-seconds", type=float, default=None)
    parser.add_argument("--init", type=Path, default=None, help="continue from this raw output")
    parser.add_argument(
        "--segments",
        type=int,
        default=1,
        help="train on CPU in this many resumable segments (work/raw-seg<i>)",
    )
    parser.add_argument("--eval-episodes", type=int, default=30)
    parser.add_argument("--eval-removed", type=int, default=10)
    parser.add_argument("--eval-other-init-states", type=int, default=0)
    parser.add_argument("--eval-seed", type=int, default=12345)
    parser.add_argument("--out", type=Path, default=HERE / "checkpoints" / "act_libero_spatial0")
    add_rule_arguments(parser)  # demos and the held-out evaluation
    args = parser.parse_args(argv)
    if args.stage in ("collect", "evaluate", "all"):
        from pytest_pbs.sim.libero import ensure_libero_config

        ensure_libero_config()
    root, npz, raw = args.work / "demos", args.work / "demos.npz", args.work / "raw"
    if args.stage in ("collect", "all"):
        if args.shards > 1:
            roots = collect_shards(
                args.work,
                args.episodes,
                args.shards,
                args.seed,
                args.min_object_distance,
                args.min_path_distance,
            )
            merge_shards(roots, root)
        else:
            collect(
                root,
                args.episodes,
                seed=args.seed,
                resume=True,
                min_object_distance=args.min_object_distance,
                min_path_distance=args.min_path_distance,
            )
        record = json.loads((root / "pbs_collection.json").read_text())
        print(
            f"collected {record['episodes']} episodes ({record['failed']} failed), "
            f"{record['frames']} frames"
        )
    if args.stage in ("export", "all"):
        print(export_arrays(root, npz), flush=True)
    if args.stage in ("train", "all"):
        settings = {
            "steps": args.steps,
            "batch_size": args.batch_size,
            "lr": args.lr,
            "shift": args.shift,
        }
        if args.segments > 1:
            summary = train_in_segments(
                npz, args.work, args.segments, args.seed, settings, args.threads, args.init
            )
        else:
            summary = train(
                npz,
                raw,
                args.seed,
                settings,
                device=args.device,
                threads=args.threads,
                time_budget=args.time_budget,
                max_seconds=args.max_seconds,
                init=args.init,
                shard=args.shard,
            )
        print(summary)
    if args.stage in ("package", "all"):
        print(package(raw, npz, args.out))
    if args.stage in ("evaluate", "all"):
        result = evaluate(
            args.out,
            args.eval_episodes,
            args.eval_seed,
            args.eval_removed,
            args.eval_other_init_states,
            min_object_distance=args.min_object_distance,
            min_path_distance=args.min_path_distance,
        )
        (args.out / "eval_summary.json").write_text(json.dumps(result, indent=1))
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
