"""The closed mitigation loop on LIBERO: uncover -> manifest -> collect -> LoRA -> re-evaluate.

``pytest-pbs mitigate``'s loop (:func:`pytest_pbs.mitigation.loop.run_loop`) on the LIBERO
example, with its settings, and LIBERO's forgetting check added:

1. **uncover**: the example's PBS test (``examples/libero``, ``-n`` workers, 7 x 7, K per
   cell) on the policy; its demo-collection manifest samples positions in the region found.
2. **collect**: LIBERO's scripted expert at the manifest's positions, with the example's scene
   settings (``PBS_LIBERO_*``: the policy's camera, image size and pick jitter), successful
   episodes only, into a LeRobotDataset.
3. **fine-tune**: LoRA through peft on the policy's own loss, each batch mixing ``--mix`` of
   the original demonstrations back in (replay: fine-tuning on blind-spot demos alone makes a
   policy forget the rest).
4. **re-evaluate**: the same PBS test on the adapter with fresh seeds.
5. **forgetting**: held-out success with the distractor out of the way, removed, and on the
   task's other init states (``train_libero_policy.evaluate``), before and after each round;
   added to ``mitigation.json`` under ``forgetting``.

Writes ``OUT/mitigation.json``, ``OUT/mitigation.html`` and ``OUT/mitigation/roundN/`` (the
runs, demonstrations, adapter, ``held_out_before.json`` and ``held_out_after.json``). Every
stage is resumable: rerun the same command after an interruption (finished stages are read
back, an interrupted PBS run goes on with ``--pbs-resume``). Run from the LIBERO venv, with
peft importable (it is in ``requirements/libero.txt``)::

    MUJOCO_GL=egl .venv-libero/bin/python examples/libero/mitigate_libero.py \\
        --out .pbs/libero-mitigation --original .pbs/libero-train/demos --rounds 2
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

BUNDLED = HERE / "checkpoints" / "act_libero_spatial0"


def loop_settings(args: argparse.Namespace) -> Any:
    """The :class:`~pytest_pbs.mitigation.loop.LoopSettings` of the LIBERO example."""
    from libero_example import settings  # type: ignore[import-not-found]

    from pytest_pbs.mitigation.loop import LoopSettings

    return LoopSettings(
        test=str(HERE),
        policy=args.policy,
        out=args.out,
        grid=args.grid,
        k=args.k,
        seed=args.seed,
        workers=args.workers,
        demos=args.demos,
        scene="libero",
        scene_kwargs=settings(),
        original=(args.original,),
        rounds=args.rounds,
        later_rounds_select=args.later_rounds_select,
        reuse=True,
        finetune={
            "steps": args.steps,
            "lr": args.lr,
            "rank": args.rank,
            "batch_size": args.batch_size,
            "mix": args.mix,
        },
    )


def held_out(policy: Path, out: Path, args: argparse.Namespace) -> dict[str, Any]:
    """The forgetting check of ``policy`` (read back from ``out`` if done before)."""
    if out.is_file():
        return dict(json.loads(out.read_text()))
    from train_libero_policy import evaluate  # type: ignore[import-not-found]

    result = evaluate(
        policy,
        episodes=args.eval_episodes,
        seed=args.eval_seed,
        removed=args.eval_removed,
        other_init_states=args.eval_other_init_states,
        min_object_distance=args.min_object_distance,
        min_path_distance=args.min_path_distance,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    return result


def add_forgetting(result: dict[str, Any], args: argparse.Namespace) -> None:
    """Held-out success before and after every round that fine-tuned, into ``mitigation.json``."""
    from pytest_pbs.core.files import atomic_write_text

    rounds = result.get("rounds") or [result]
    checks, base = [], args.policy
    for summary in rounds:
        if "adapter" not in summary:  # no blind spot found: nothing was tuned
            break
        directory = args.out / "mitigation" / f"round{summary['round']}"
        adapter = Path(summary["adapter"])
        checks.append(
            {
                "round": summary["round"],
                "before": held_out(base, directory / "held_out_before.json", args),
                "after": held_out(adapter, directory / "held_out_after.json", args),
            }
        )
        base = directory / "merged"  # the next round's base (the loop merges it)
    result["forgetting"] = checks
    text = json.dumps(result, indent=1, default=str) + "\n"
    atomic_write_text(args.out / "mitigation.json", text)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    from collect_libero_demos import add_rule_arguments  # type: ignore[import-not-found]

    from pytest_pbs.commands.mitigate import add_round_arguments

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / ".pbs" / "libero-mitigation")
    parser.add_argument("--policy", type=Path, default=BUNDLED)
    parser.add_argument(
        "--original", type=Path, required=True, help="the policy's training demos (replay)"
    )
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--k", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="seed of the first uncover run")
    parser.add_argument("--demos", type=int, default=60, help="demonstrations per round")
    parser.add_argument("--mix", type=float, default=0.5)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--rank", type=int, default=16)
    parser.add_argument("--batch-size", type=int, default=16)
    add_round_arguments(parser)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--eval-episodes", type=int, default=30)
    parser.add_argument("--eval-removed", type=int, default=10)
    parser.add_argument("--eval-other-init-states", type=int, default=20)
    parser.add_argument("--eval-seed", type=int, default=54321)
    # The policy's demo rule: the held-out "out of the way" placements must be drawn from it.
    add_rule_arguments(parser)
    parser.add_argument(
        "--before", type=Path, default=None, help="a finished PBS run of --policy to start from"
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the loop; 0 when it completed (whatever the numbers)."""
    args = parse_args(argv)
    from pytest_pbs.mitigation.loop import run_loop
    from pytest_pbs.sim.libero import ensure_libero_config

    ensure_libero_config()
    first = args.out / "mitigation" / "round1" / "before"
    if args.before is not None and not first.is_dir():
        shutil.copytree(args.before, first)  # the loop reuses a finished run it finds there
    result = run_loop(loop_settings(args), log=lambda line: print(line, flush=True))
    add_forgetting(result, args)
    print(f"mitigate-libero: wrote {args.out / 'mitigation.json'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
