"""``pytest-pbs mitigate TEST --policy CKPT --out DIR``: the closed loop on a pbs test.

Uncover (the test under pytest) -> demo-collection manifest -> scripted-expert demonstrations
at its positions -> LoRA fine-tune -> re-evaluation on fresh seeds, for ``--rounds`` rounds;
writes ``DIR/mitigation.json`` and ``DIR/mitigation.html`` (:mod:`pytest_pbs.mitigation.loop`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pytest_pbs.commands import scene_kwargs

HELP = "uncover -> collect demos -> LoRA fine-tune -> re-evaluate, on a pbs test"


def add_round_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``--rounds`` and ``--later-rounds-select`` (also used by the LIBERO example)."""
    parser.add_argument("--rounds", type=int, default=1, help="mitigation rounds (1)")
    parser.add_argument(
        "--later-rounds-select",
        default=None,
        metavar="RULE",
        help="cell selection that picks rounds 2.. targets from the previous re-evaluation "
        "(e.g. kneedle, the paper's rounds protocol: the top-LLR cells even when nothing is "
        "significant); default: that run's own regions, so the loop stops once none is left",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument("test", metavar="TEST", help="the pbs test (path or node id)")
    parser.add_argument("--policy", required=True, type=Path, metavar="CKPT", help="checkpoint")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    parser.add_argument("--grid", type=int, default=7, help="--pbs-grid of the runs (7)")
    parser.add_argument("--k", type=int, default=20, help="--pbs-k of the runs (20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first uncover run (0)")
    parser.add_argument("--workers", type=int, default=2, help="-n of the runs (2)")
    parser.add_argument("--demos", type=int, default=240, help="demonstrations per round (240)")
    add_round_arguments(parser)
    parser.add_argument(
        "--scene",
        help="scene that collects the demos (name or module:Class; default the manifest's)",
    )
    parser.add_argument(
        "--scene-arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="scene constructor argument, e.g. image_size=64 (repeatable; the policy's camera)",
    )
    parser.add_argument(
        "--original",
        action="append",
        default=[],
        type=Path,
        metavar="DATASET",
        help="the policy's original demonstrations, replayed in the fine-tune (repeatable)",
    )
    parser.add_argument(
        "--policy-option",
        default="--pbs-policy",
        help="the test's command-line option naming the policy (default --pbs-policy)",
    )
    parser.add_argument(
        "--pytest-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="another argument for every PBS run (repeatable)",
    )
    parser.add_argument("--mix", type=float, default=0.3, help="share of --original per batch")
    parser.add_argument("--steps", type=int, default=1500, help="fine-tune steps per round")
    parser.add_argument("--lr", type=float, default=1e-3, help="fine-tune learning rate")
    parser.add_argument("--rank", type=int, default=16, help="LoRA rank")
    parser.add_argument("--batch-size", type=int, default=32, help="fine-tune batch size")
    parser.add_argument(
        "--target-modules", default=None, help="comma-separated LoRA targets (default: the loop's)"
    )
    parser.add_argument("--device", default="cpu", help="fine-tune device (cpu, cuda)")
    parser.add_argument(
        "--reuse", action="store_true", help="keep the finished stages of an earlier run in --out"
    )


def run(args: argparse.Namespace) -> int:
    """Run the loop; 0 when it completed (whatever the numbers)."""
    from pytest_pbs.mitigation.loop import LoopSettings, run_loop

    finetune: dict[str, object] = {
        "steps": args.steps,
        "lr": args.lr,
        "rank": args.rank,
        "batch_size": args.batch_size,
        "mix": args.mix,
        "device": args.device,
    }
    if args.target_modules:
        finetune["target_modules"] = tuple(m for m in args.target_modules.split(",") if m)
    settings = LoopSettings(
        test=args.test,
        policy=args.policy,
        out=args.out,
        grid=args.grid,
        k=args.k,
        seed=args.seed,
        workers=args.workers,
        demos=args.demos,
        scene=args.scene,
        scene_kwargs=scene_kwargs(args.scene_arg),
        original=tuple(args.original),
        policy_option=args.policy_option,
        pytest_args=tuple(args.pytest_arg),
        rounds=args.rounds,
        later_rounds_select=args.later_rounds_select,
        reuse=args.reuse,
        finetune=finetune,
    )
    run_loop(settings, log=lambda line: print(line, flush=True))
    return 0
