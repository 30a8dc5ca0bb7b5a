"""``pytest-pbs finetune --policy CKPT --dataset DIR --out OUT``: LoRA fine-tune with peft."""

from __future__ import annotations

import argparse

from pytest_pbs.mitigation.finetune import DEFAULT_TARGET_MODULES, FinetuneSettings

HELP = "LoRA-fine-tune a LeRobot policy on demonstration datasets (peft; base weights frozen)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    defaults = FinetuneSettings()
    parser.add_argument("--policy", required=True, metavar="CKPT", help="base checkpoint folder")
    parser.add_argument(
        "--dataset",
        required=True,
        action="append",
        metavar="DIR",
        help="LeRobotDataset of the new demonstrations (repeatable)",
    )
    parser.add_argument("--out", required=True, metavar="OUT_DIR", help="adapter folder to write")
    parser.add_argument(
        "--original",
        action="append",
        default=[],
        metavar="DIR",
        help="original training data to mix in (repeatable)",
    )
    parser.add_argument(
        "--mix",
        type=float,
        default=defaults.mix,
        help=f"share of each batch from --original (default {defaults.mix})",
    )
    parser.add_argument("--rank", type=int, default=defaults.rank, help="LoRA rank r")
    parser.add_argument("--alpha", type=int, default=defaults.alpha, help="LoRA alpha")
    parser.add_argument(
        "--target-modules",
        default=",".join(DEFAULT_TARGET_MODULES),
        help="comma-separated module names that get adapters",
    )
    parser.add_argument("--steps", type=int, default=defaults.steps, help="optimisation steps")
    parser.add_argument("--lr", type=float, default=defaults.lr, help="learning rate")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--device", default=defaults.device, help="cpu or cuda")


def run(args: argparse.Namespace) -> int:
    """Fine-tune and print the summary."""
    from pytest_pbs.mitigation.finetune import finetune

    settings = FinetuneSettings(
        rank=args.rank,
        alpha=args.alpha,
        target_modules=tuple(m.strip() for m in args.target_modules.split(",") if m.strip()),
        steps=args.steps,
        lr=args.lr,
        batch_size=args.batch_size,
        mix=args.mix if args.original else 0.0,
        seed=args.seed,
        device=args.device,
    )
    summary = finetune(args.policy, args.dataset, args.out, settings, original=args.original)
    print(
        f"finetune: {summary.trainable_parameters} trainable parameters, loss "
        f"{summary.first_loss:.4f} -> {summary.final_loss:.4f} in {summary.wall_time:.1f} s; "
        f"adapter written to {summary.out}"
    )
    return 0
