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
    REPO_ID,
    SUITE,
    TASK_ID,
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


def collect_shards(work: Path, episodes: int, shards: int, seed: int = 0) -> list[Path]:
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


def evaluate(checkpoint: Path, episodes: int = 10, seed: int = 12345) -> dict[str, Any]:
    """Held-out success: the distractor out of the way (fresh draws of the demos' rule) and removed.

    Parameters
    ----------
    checkpoint
        The packaged checkpoint folder.
    episodes
        Rollouts with the distractor out of the way. With it removed, two rollouts: every
        episode then starts from the same state (init state 0) and the policy is
        deterministic, so more would repeat the first.
    seed
        Seed of the held-out placement stream (the demos used 0).
    """
    from pytest_pbs.policies.lerobot_policy import load_policy
    from pytest_pbs.run.rollout import run_rollout
    from pytest_pbs.sim import load_scene

    scene = load_scene(
        "libero", suite=SUITE, task_id=TASK_ID, cameras=(CAMERA,), image_size=IMAGE_SIZE
    )
    policy = load_policy(checkpoint, scene=scene, num_threads=1)
    start, cpu0 = time.perf_counter(), time.process_time()
    try:
        draws = demo_placements(scene, seed)
        far = [run_rollout(scene, policy, next(draws)[:2], seed=seed + i) for i in range(episodes)]
        removed = [run_rollout(scene, policy, None, seed=seed + i) for i in range(2)]
    finally:
        scene.close()
    return {
        "success_distractor_out_of_the_way": sum(r.success for r in far) / len(far),
        "out_of_the_way_episodes": len(far),
        "success_distractor_removed": sum(r.success for r in removed) / len(removed),
        "removed_episodes": len(removed),
        "errors": [r.error for r in far + removed if r.error is not None],
        "placements": [[r.x, r.y, bool(r.success)] for r in far],
        "wall_s": round(time.perf_counter() - start, 1),
        "cpu_s": round(time.process_time() - cpu0, 1),
    }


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
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, default=HERE / "checkpoints" / "act_libero_spatial0")
    args = parser.parse_args(argv)
    if args.stage in ("collect", "evaluate", "all"):
        from pytest_pbs.sim.libero import ensure_libero_config

        ensure_libero_config()
    root, npz, raw = args.work / "demos", args.work / "demos.npz", args.work / "raw"
    if args.stage in ("collect", "all"):
        if args.shards > 1:
            roots = collect_shards(args.work, args.episodes, args.shards, args.seed)
            merge_shards(roots, root)
        else:
            collect(root, args.episodes, seed=args.seed, resume=True)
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
        result = evaluate(args.out, args.eval_episodes)
        (args.out / "eval_summary.json").write_text(json.dumps(result, indent=1))
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
