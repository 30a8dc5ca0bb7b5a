"""``make mitigate``: uncover -> manifest -> collect -> fine-tune -> re-evaluate, on the bundled
scene and policy, then ``pbs-report/mitigation.json`` and ``pbs-report/mitigation.html``.

Every stage is real: the PBS runs are the example test under pytest (``-n`` workers), the
demonstrations come from the scene's scripted expert at the manifest's positions, the original
data is re-collected with the bundled policy's own data-collection rule
(``examples/collect_demos.py``), the fine-tune is LoRA through peft on the policy's own loss, and
the after run uses fresh seeds. ``--rounds R`` repeats the loop on the adapted policy.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "examples" / "checkpoints" / "act_tabletop"
#: LoRA targets of the loop: ACT's transformer feed-forward and attention outputs *and* its
#: ResNet's convolutions plus the image projection. The blind spot is visual (the look-alike
#: is taken for the cube), and adapters on the transformer alone cut the in-region failure
#: rate by only a quarter (measured: 0.64 -> 0.48 with 120 demos, r = 8).
LOOP_TARGET_MODULES = (
    "linear1",
    "linear2",
    "out_proj",
    "encoder_img_feat_input_proj",
    "conv1",
    "conv2",
)


def _examples_module(name: str) -> Any:
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pbs_run(out: Path, policy: Path, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    """The PBS search of the example test; returns its report (exit 0 or 1 both fine).

    With ``--reuse``, a report already in ``out`` (a finished run of the same command) is
    returned instead of running again."""
    done = sorted(out.glob("*.report.json")) if args.reuse else []
    if done:
        print(f"mitigate: reusing {done[0]}", flush=True)
        return dict(json.loads(done[0].read_text()), _stem=done[0].name[: -len(".report.json")])
    command = [
        sys.executable,
        "-m",
        "pytest",
        str(ROOT / "examples" / "test_bundled_policy.py"),
        f"--pbs-grid={args.grid}",
        f"--pbs-k={args.k}",
        f"--pbs-seed={seed}",
        f"--pbs-report={out}",
        f"--pbs-demos={args.demos}",
        f"--pbs-policy={policy}",
        "-n",
        str(args.workers),
        "-q",
        "-p",
        "no:cacheprovider",
    ]
    print("mitigate: $", " ".join(command), flush=True)
    code = subprocess.call(command, cwd=ROOT)
    if code not in (0, 1):
        raise SystemExit(f"mitigate: the PBS run failed (pytest exit code {code})")
    (report_path,) = out.glob("*.report.json")
    return dict(json.loads(report_path.read_text()), _stem=report_path.name[: -len(".report.json")])


def main(argv: list[str] | None = None) -> int:
    """Run the loop; 0 when it completed (whatever the numbers)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "pbs-report")
    parser.add_argument("--policy", type=Path, default=BUNDLED)
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--k", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="seed of the first uncover run")
    parser.add_argument("--demos", type=int, default=240, help="demonstrations per round")
    parser.add_argument(
        "--original-episodes",
        type=int,
        default=150,
        help="original-style episodes re-collected to mix in",
    )
    parser.add_argument("--mix", type=float, default=0.3)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--rank", type=int, default=16)
    parser.add_argument(
        "--target-modules",
        default=",".join(LOOP_TARGET_MODULES),
        help="comma-separated module names that get LoRA adapters",
    )
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="reuse the finished stages of an earlier run into --out (reports, adapters, merged "
        "weights) and run only the rest",
    )
    args = parser.parse_args(argv)

    from pytest_pbs.mitigation.collect import collect_from_manifest
    from pytest_pbs.mitigation.finetune import (
        FinetuneSettings,
        FinetuneSummary,
        finetune,
        save_merged,
    )
    from pytest_pbs.mitigation.summary import mitigation_summary
    from pytest_pbs.report.mitigation_html import write_mitigation_html
    from pytest_pbs.sim import load_scene

    collect_demos = _examples_module("collect_demos")
    work = args.out / "mitigation"
    work.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    def timed(name: str, func: Any, *a: Any, **kw: Any) -> Any:
        start = time.perf_counter()
        value = func(*a, **kw)
        timings[name] = round(time.perf_counter() - start, 1)
        print(f"mitigate: {name} took {timings[name]:.1f} s", flush=True)
        return value

    original = work / "original"
    if not (original / "meta" / "info.json").is_file():
        timed(
            "collect original data",
            collect_demos.collect,
            original,
            args.original_episodes,
            seed=1000,
        )
    policy, seed = args.policy, args.seed
    rounds: list[dict[str, Any]] = []
    before_dir = work / "round1" / "before"
    before = timed("uncover round 1", pbs_run, before_dir, policy, seed, args)
    for number in range(1, args.rounds + 1):
        directory = work / f"round{number}"
        if not before.get("regions"):
            print("mitigate: no blind spot found: nothing to mitigate", flush=True)
            rounds.append({"round": number, "note": "no blind spot found", "before": before})
            break
        # the before run of round r > 1 is round r - 1's after run, and its manifest is there
        manifest = before_dir / f"{before['_stem']}.manifest.json"
        scene = load_scene("tabletop", image_size=collect_demos.IMAGE_SIZE)
        collected = timed(
            f"collect demos round {number}",
            collect_from_manifest,
            manifest,
            directory / "demos",
            scene=scene,
        )
        scene.close()
        settings = FinetuneSettings(
            rank=args.rank,
            alpha=2 * args.rank,
            target_modules=tuple(m for m in args.target_modules.split(",") if m),
            steps=args.steps,
            lr=args.lr,
            batch_size=args.batch_size,
            mix=args.mix,
            seed=number,
            device=args.device,
        )
        adapter = directory / "adapter"
        if args.reuse and (adapter / "finetune_summary.json").is_file():
            print(f"mitigate: reusing {adapter}", flush=True)
            tuned = FinetuneSummary(**json.loads((adapter / "finetune_summary.json").read_text()))
        else:
            tuned = timed(
                f"finetune round {number}",
                finetune,
                policy,
                [directory / "demos"],
                adapter,
                settings,
                original=[original],
            )
        after = timed(
            f"re-evaluate round {number}",
            pbs_run,
            directory / "after",
            adapter,
            seed + 1000 * number,
            args,
        )
        summary = mitigation_summary(
            before,
            after,
            n_demos=collected.collected + collected.already,
            adapter=str(adapter.relative_to(ROOT) if adapter.is_relative_to(ROOT) else adapter),
            extra={
                "round": number,
                "seeds": {"before": seed + 1000 * (number - 1), "after": seed + 1000 * number},
                "unsuccessful_positions": collected.unsuccessful,
                "finetune": {
                    "steps": tuned.settings["steps"],
                    "final_loss": tuned.final_loss,
                    "trainable_parameters": tuned.trainable_parameters,
                },
            },
        )
        rounds.append(summary)
        write_mitigation_html(summary, before, after, directory / "mitigation.html")
        before, before_dir = after, directory / "after"
        if number < args.rounds:
            # the next round's LoRA goes on top of this round's merged weights
            merged = directory / "merged"
            if args.reuse and (merged / "config.json").is_file():
                policy = merged
            else:
                policy = save_merged(adapter, merged)
    result = dict(rounds[0]) if rounds else {}
    result.pop("_stem", None)
    for key in ("before", "after"):
        if isinstance(result.get(key), dict):
            result[key].pop("_stem", None)
    result["rounds"] = rounds if len(rounds) > 1 else None
    result["stage_seconds"] = timings
    (args.out / "mitigation.json").write_text(json.dumps(result, indent=1, default=str) + "\n")
    if (work / "round1" / "mitigation.html").is_file():
        (args.out / "mitigation.html").write_text((work / "round1" / "mitigation.html").read_text())
    print(
        json.dumps({k: result.get(k) for k in ("before", "after", "change")}, indent=1, default=str)
    )
    print(f"mitigate: wrote {args.out / 'mitigation.json'} and {args.out / 'mitigation.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
